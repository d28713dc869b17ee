"""Houses of one's own: a HouseExpo plan converts (sim_worker/house/houseexpo.py), `feudalnav episodes --split NAME
--houses DIR` builds its episodes (sim_worker/episodes/user_splits.py), GET /splits lists it, and the oracle solves
them at 100 % through the service."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from services.metrics import CURVATURES, DIFFICULTIES
from sim_worker.house.houseexpo import HouseExpoError, convert_houseexpo
from sim_worker.house.schema import parse_house
from sim_worker.world.geodesic import geodesic_distance
from sim_worker.world.navgrid import NavGrid
from tests.test_service_support import Service

# a plan as HouseExpo writes them (id, verts, room_category boxes [x_min, y_min, x_max, y_max]): four rooms whose
# boxes overlap or leave slivers of up to 0.1 m between them, as the public plans' boxes do
PLAN: dict[str, Any] = {
    "id": "0a1b2c3d4e5f60718293a4b5c6d7e8f9", "room_num": 4, "bbox": {"min": [0, 0], "max": [10, 7]},
    "verts": [[0, 0], [10, 0], [10, 7], [0, 7]],
    "room_category": {"living_room": [[0.0, 0.0, 6.05, 4.0]], "kitchen": [[6.0, 0.0, 10.0, 3.9]],
                      "bedroom": [[0.0, 4.1, 5.0, 7.0]], "bathroom": [[5.0, 4.0, 7.5, 7.0]]},
}


def feudalnav(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=timeout, check=False)


def test_a_plan_converts_to_a_house_whose_rooms_all_connect() -> None:
    house, report = convert_houseexpo(PLAN)
    assert (report.rooms, report.dropped) == (4, [])
    assert house.name == "hx_0a1b2c3d4e5f6071" and house.split == "custom"
    again, _ = convert_houseexpo(PLAN)
    assert again.model_dump() == house.model_dump()  # deterministic: materials and objects from the plan's id
    assert parse_house(house.model_dump(mode="json")) == house  # a valid house file
    assert {d.rooms[0] for d in house.doors} | {d.rooms[1] for d in house.doors} == {r.name for r in house.rooms}
    grid = NavGrid.from_house(house)
    centres = [((r.min[0] + r.max[0]) / 2, (r.min[1] + r.max[1]) / 2) for r in house.rooms]
    for xy in centres[1:]:
        assert geodesic_distance(grid, centres[0], xy) < 20.0, (xy, house.doors)  # through the doorways
    assert any(o.name.startswith("cabinet_") for o in house.objects)


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"verts": [[0, 0], [10, 0]]}, "open outline: `verts` has 2 distinct points"),
        ({"verts": [[0, 0], [10, 7], [10, 0], [0, 7]]}, "open outline: `verts` crosses itself"),
        ({"verts": "square"}, "no outline"),
        ({"room_category": {}}, "no room"),
        ({"room_category": {"closet": [[0, 0, 0.5, 3]]}}, "no room: every room box is narrower than 0.8 m"),
        ({"room_category": {"closet": [[0, 0, 2, 2]]}}, "too small: 4.0 m2 of rooms"),
        ({"room_category": {"kitchen": [[0, 0, "x", 3]]}}, "room_category.kitchen[0]: expected a finite number, got 'x'"),
        ({"verts": [[0, 0], [10, float("nan")], [10, 7]]}, "verts[1][1]: expected a finite number"),
    ],
)
def test_a_plan_it_cannot_convert_is_refused_saying_why(change: dict[str, Any], why: str) -> None:
    with pytest.raises(HouseExpoError, match=why.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
        convert_houseexpo({**PLAN, **change})


def test_rooms_no_doorway_reaches_are_left_out_and_named() -> None:
    plan = {**PLAN, "room_category": {**PLAN["room_category"], "storage": [[8.5, 5.5, 10.0, 7.0]]}}
    house, report = convert_houseexpo(plan)
    assert report.dropped == ["storage_0 (no doorway to the other rooms)"]
    assert "storage_0" not in {r.name for r in house.rooms}


@pytest.fixture(scope="module")
def user_split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """DATA with split `mine`, made by the commands a user runs: import the plan, build its episodes."""
    work = tmp_path_factory.mktemp("user-houses")
    (work / "plan.json").write_text(json.dumps(PLAN))
    made = feudalnav("houses", "import", "--format", "houseexpo", str(work / "plan.json"), "--out", str(work / "houses"))
    assert made.returncode == 0, made.stderr
    assert "4 rooms, 5 doorways" in made.stdout
    built = feudalnav("episodes", "--split", "mine", "--houses", str(work / "houses"), "--per-cell", "2", "--data-dir", str(work / "data"))
    assert built.returncode == 0, built.stderr
    for c in CURVATURES:
        for d in DIFFICULTIES:
            assert f"{c}_{d}" in built.stdout
    return work


def test_import_refuses_to_overwrite_and_names_a_bad_plan(user_split: Path) -> None:
    again = feudalnav("houses", "import", "--format", "houseexpo", str(user_split / "plan.json"), "--out", str(user_split / "houses"))
    assert again.returncode == 2 and "would replace" in again.stderr and "--force" in again.stderr
    bad = user_split / "bad.json"
    bad.write_text(json.dumps({**PLAN, "room_category": {}}))
    refused = feudalnav("houses", "import", "--format", "houseexpo", str(bad), "--out", str(user_split / "other"))
    assert refused.returncode == 2 and f"{bad}: cannot convert: no room" in refused.stderr
    assert not (user_split / "other").exists()


def test_the_episodes_of_ones_own_houses_fill_every_cell_or_say_why(user_split: Path, tmp_path: Path) -> None:
    episodes = user_split / "data" / "episodes" / "mine"
    assert json.loads((episodes / "unfilled.json").read_text()) == {}
    assert (user_split / "data" / "houses" / "mine" / "hx_0a1b2c3d4e5f6071.json").is_file()
    # one small room: no pair 5 m apart, and the report says so for each hard cell
    box = {**PLAN, "id": "box", "verts": [[0, 0], [4, 0], [4, 3], [0, 3]], "room_category": {"living": [[0, 0, 4, 3]]}}
    (tmp_path / "plans").mkdir()
    (tmp_path / "plans" / "box.json").write_text(json.dumps(box))
    assert feudalnav("houses", "import", "--format", "houseexpo", str(tmp_path / "plans" / "box.json"), "--out", str(tmp_path / "h")).returncode == 0
    built = feudalnav("episodes", "--split", "small", "--houses", str(tmp_path / "h"), "--per-cell", "2", "--data-dir", str(tmp_path / "d"))
    assert built.returncode == 0, built.stderr
    assert "straight_hard: 0 of 2: the houses ran out of straight" in built.stdout and "5-10 m apart" in built.stdout
    assert set(json.loads((tmp_path / "d" / "episodes" / "small" / "unfilled.json").read_text())) >= {"straight_hard", "curved_hard"}
    generated = feudalnav("episodes", "--split", "test", "--houses", str(tmp_path / "h"), "--data-dir", str(tmp_path / "d"))
    assert generated.returncode == 2 and "is a generated split" in generated.stderr
    # another house under a name split `small` already has: refused, nothing replaced
    other = {**box, "verts": [[0, 0], [5, 0], [5, 3], [0, 3]], "room_category": {"living": [[0, 0, 5, 3]]}}
    (tmp_path / "plans" / "box.json").write_text(json.dumps(other))
    assert feudalnav("houses", "import", "--format", "houseexpo", str(tmp_path / "plans" / "box.json"), "--out", str(tmp_path / "h2")).returncode == 0
    clash = feudalnav("episodes", "--split", "small", "--houses", str(tmp_path / "h2"), "--data-dir", str(tmp_path / "d"))
    assert clash.returncode == 2 and "holds another house of that name" in clash.stderr
    clash = feudalnav("episodes", "--split", "small2", "--houses", str(tmp_path / "h2"), "--data-dir", str(tmp_path / "d"))
    assert clash.returncode == 2 and "is taken by split 'small'" in clash.stderr


@pytest.mark.slow
def test_the_oracle_solves_them_through_the_service_and_splits_lists_them(user_split: Path, tmp_path: Path) -> None:
    svc = Service(data_dir=user_split / "data", log_dir=tmp_path)
    try:
        svc.start_api()
        with svc.client() as c:
            splits = {s["name"]: s for s in c.get("/splits").json()}
        mine = splits["mine"]
        assert (mine["episodes"], mine["houses"], mine["house_files"]) == (12, 1, 1)
        assert set(mine["cells"].values()) == {2} and "smoke" in mine["subsets"]
        svc.start_sim("sim-0", 2)
        job = svc.submit(agent="oracle", split="mine")
        done = svc.wait_job(job["id"], timeout=240)
        assert done["state"] == "done" and done["total"] == 12, svc.logs()
        with svc.client() as c:
            results = c.get(f"/jobs/{job['id']}/results").json()
        assert all(cell["success"] == 100.0 for cell in results["table"]), results["table"]
    finally:
        svc.stop()
