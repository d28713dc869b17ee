"""tools/uv_install.py: pip's install settings become uv's arguments, and what cannot be translated is refused."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("uv_install", ROOT / "tools" / "uv_install.py")
assert _spec is not None and _spec.loader is not None
uv_install = importlib.util.module_from_spec(_spec)
sys.modules["uv_install"] = uv_install
_spec.loader.exec_module(uv_install)

THIS_MACHINE = """\
:env:.cert='/etc/ssl/certs/ca-certificates.crt'
:env:.default-timeout='180'
:env:.disable-pip-version-check='1'
:env:.find-links='/opt/wheels'
global.cert='/etc/ssl/certs/ca-certificates.crt'
global.constraint='/etc/xdg/pip/constraints.txt'
global.extra-index-url='file:///opt/pypi/simple file:///opt/pypi-more/simple'
global.find-links='/opt/wheels'
"""


def test_this_machines_pip_config_becomes_the_same_sources_for_uv() -> None:
    args, env = uv_install.uv_arguments(uv_install.parse_pip_config(THIS_MACHINE))
    assert args == ["--constraint", "/etc/xdg/pip/constraints.txt",
                    "--extra-index-url", "file:///opt/pypi/simple", "--extra-index-url", "file:///opt/pypi-more/simple",
                    "--find-links", "/opt/wheels", "--index-strategy", "unsafe-best-match"]
    assert env == {"SSL_CERT_FILE": "/etc/ssl/certs/ca-certificates.crt"}


def test_the_environment_overrides_the_install_section_which_overrides_global() -> None:
    listing = "global.index-url='https://a/simple'\ninstall.index-url='https://b/simple'\n"
    assert uv_install.parse_pip_config(listing)["index-url"] == "https://b/simple"
    listing += ":env:.index-url='https://c/simple'\ndownload.index-url='https://d/simple'\n"
    assert uv_install.parse_pip_config(listing)["index-url"] == "https://c/simple"
    args, _ = uv_install.uv_arguments({"index-url": "https://c/simple", "no-index": "false"})
    assert args[:2] == ["--index-url", "https://c/simple"] and "--no-index" not in args
    assert "--no-index" in uv_install.uv_arguments({"no-index": "yes"})[0]


@pytest.mark.parametrize("key", ["trusted-host", "proxy", "prefer-binary", "only-binary", "pre"])
def test_a_setting_that_changes_what_is_installed_and_has_no_translation_is_refused_by_name(key: str) -> None:
    with pytest.raises(uv_install.UntranslatableSetting, match=key):
        uv_install.uv_arguments({key: "x"})


def test_install_returns_the_untranslatable_status_without_running_uv(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(uv_install, "pip_settings", lambda python: {"trusted-host": "example.org"})
    ran: list[object] = []
    monkeypatch.setattr(uv_install.subprocess, "run", lambda *a, **k: ran.append(a))
    assert uv_install.install(tmp_path, ["-e", "."]) == uv_install.UNTRANSLATABLE
    assert ran == []


def test_an_unreadable_config_line_is_refused_not_skipped() -> None:
    with pytest.raises(uv_install.UntranslatableSetting, match="could not be read"):
        uv_install.parse_pip_config("global.find-links=/opt/wheels\n")


_URL = st.from_regex(r"file:///[a-z]{1,8}(/[a-z]{1,8}){0,2}", fullmatch=True)


@given(finds=st.lists(_URL, max_size=4), extras=st.lists(_URL, max_size=4))
def test_every_listed_source_reaches_uv_once_in_order(finds: list[str], extras: list[str]) -> None:
    listing = f"global.find-links={' '.join(finds)!r}\nglobal.extra-index-url={' '.join(extras)!r}\n"
    args, _ = uv_install.uv_arguments(uv_install.parse_pip_config(listing))
    pairs = list(zip(args[::2], args[1::2]))
    assert [v for k, v in pairs if k == "--find-links"] == finds
    assert [v for k, v in pairs if k == "--extra-index-url"] == extras
