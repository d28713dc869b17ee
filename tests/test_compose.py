"""docker-compose.yml stays consistent with the CLI: every command it runs parses, and the wiring holds."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

from services.cli import build_parser  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]


def _argv(service: dict) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def feudalnav_services() -> list[str]:
    return [name for name, svc in SERVICES.items() if _argv(svc)[:1] == ["feudalnav"]]


def test_expected_services() -> None:
    assert {"router", "api", "sim-worker", "agent-worker"} <= set(SERVICES)
    assert set(feudalnav_services()) == {"api", "sim-worker", "agent-worker"}


@pytest.mark.parametrize("name", ["api", "sim-worker", "agent-worker"])
def test_every_command_parses_with_the_cli(name: str) -> None:
    argv = _argv(SERVICES[name])
    args = build_parser().parse_args(argv[1:])
    assert args.command == argv[1]
    assert callable(args.func)


def test_router_is_the_zenoh_image_of_the_pinned_release() -> None:
    router = SERVICES["router"]
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh"
    pin = re.search(r'"eclipse-zenoh==([\d.]+)"', (ROOT / "pyproject.toml").read_text())
    assert pin and tag == pin.group(1)
    argv = _argv(router)
    assert "--no-multicast-scouting" in argv
    assert argv[argv.index("--listen") + 1] == "tcp/0.0.0.0:7447"


def test_everyone_connects_to_the_router_and_nobody_embeds_one() -> None:
    for name in feudalnav_services():
        args = build_parser().parse_args(_argv(SERVICES[name])[1:])
        assert args.connect == ["tcp/router:7447"], name
        assert "router" in SERVICES[name].get("depends_on", []), name
    api = build_parser().parse_args(_argv(SERVICES["api"])[1:])
    assert api.listen is None  # --connect: no embedded router in the api container


def test_workers_scale_and_share_the_data_volume() -> None:
    for name in ("sim-worker", "agent-worker"):
        svc = SERVICES[name]
        assert "container_name" not in svc and "ports" not in svc, f"{name} must be scalable (--scale)"
        assert svc["deploy"]["replicas"] >= 1
    for name in ("api", "sim-worker"):
        mounts = SERVICES[name]["volumes"]
        assert any(str(v).split(":")[0] in COMPOSE["volumes"] and str(v).endswith(":/data") for v in mounts), name
        assert SERVICES[name]["environment"]["FEUDALNAV_DATA_DIR"] == "/data"
    sim = build_parser().parse_args(_argv(SERVICES["sim-worker"])[1:])
    assert str(sim.data_dir) == "/data"
