"""NRNS episode generation: the protocol's rules, determinism, subsets, resumption, file errors."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.episodes import EpisodeFormatError, read_episode_file, write_episode_file
from services.metrics import DIFFICULTIES
from sim_worker.episodes.generate import (
    CELLS,
    DIFFICULTY_BINS_M,
    FOLLOWER_GOAL_RADIUS_M,
    GENERATOR_VERSION,
    HouseEpisodes,
    classify_curvature,
    classify_difficulty,
    generate_house_episodes,
    make_candidate,
    make_start,
    rotation_deg,
)
from sim_worker.episodes.splits import generate_split_episodes, interleave, load_episodes
from sim_worker.world.follower import follow
from sim_worker.world.geodesic import geodesic_distance, sample_field
from sim_worker.house.splits import house_for
from sim_worker.world.navgrid import NavGrid
from tests.house_fixtures import apartment

HOUSES = [apartment(f"apt{i}", seed=100 + i) for i in range(3)]
GRIDS = {h.name: NavGrid.from_house(h) for h in HOUSES}
PER_CELL = 3


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("episodes")
    report = generate_split_episodes(HOUSES, "test", out, per_cell=PER_CELL, workers=1)
    assert report.shortfall == {}
    assert {c: s.count for c, s in report.cells.items()} == {c: PER_CELL for c in CELLS}
    return out


def test_classifiers_follow_nrns() -> None:
    assert classify_difficulty(1.49) is None and classify_difficulty(1.5) == "easy"
    assert classify_difficulty(3.0) == "medium" and classify_difficulty(5.0) == "hard"
    assert classify_difficulty(10.0) is None
    assert classify_curvature(5.0, 4.5, 0.0, math.radians(34.99)) == "straight"
    assert classify_curvature(5.0, 4.5, 0.0, math.radians(36)) == "curved"
    assert classify_curvature(6.1, 5.0, 0.0, 0.0) == "curved"  # ratio above 1.2
    assert rotation_deg(math.radians(170), math.radians(-170)) == pytest.approx(20.0)


def test_every_episode_satisfies_its_rules(built: Path) -> None:
    episodes = load_episodes("test", episodes_dir=built)
    assert len(episodes) == 6 * PER_CELL
    assert len({e.key for e in episodes}) == len(episodes)
    for e in episodes:
        grid = GRIDS[e.scene_id]
        assert grid.is_free(e.start.x, e.start.y) and grid.is_free(e.goal.x, e.goal.y)
        geo = geodesic_distance(grid, (e.start.x, e.start.y), (e.goal.x, e.goal.y))
        euc = math.hypot(e.goal.x - e.start.x, e.goal.y - e.start.y)
        assert geo == pytest.approx(e.geodesic_distance, rel=1e-6)
        assert e.length_shortest == e.geodesic_distance
        assert euc == pytest.approx(e.euclidean_distance, abs=1e-6)
        assert euc > 1.0  # degenerate pairs are rejected
        lo, hi = DIFFICULTY_BINS_M[e.difficulty]
        assert lo <= geo < hi
        rot = rotation_deg(e.start.yaw, e.goal.yaw)
        straight = geo / (euc + 1e-5) < 1.2 and rot <= 35.0
        assert e.curvature == ("straight" if straight else "curved"), (e.key, geo, euc, rot)
        assert e.info["house_seed"] is not None and e.info["follower_steps"] > 0


# Real test houses, where generator version 1 wrote length_shortest up to 1.3 cm below the straight line
# (FMM's value at the goal, unbounded).
_REAL = {name: house_for(name) for name in ("test_005", "test_006", "test_012")}
_REAL_GRIDS = {name: NavGrid.from_house(h) for name, h in _REAL.items()}


@settings(max_examples=30, deadline=None)
@given(
    house=st.sampled_from(sorted(_REAL) + [h.name for h in HOUSES]),
    candidate=st.integers(0, 5000),
    difficulty=st.sampled_from(DIFFICULTIES),
)
def test_length_shortest_is_never_below_the_straight_line(house: str, candidate: int, difficulty: str) -> None:
    h = _REAL.get(house) or next(x for x in HOUSES if x.name == house)
    grid = _REAL_GRIDS.get(house) or GRIDS[house]
    start = make_start(grid, "test", h, candidate)
    result = make_candidate(grid, h, "test", start, candidate, difficulty)
    if result.episode is None:
        return
    e = result.episode
    assert e.length_shortest == e.geodesic_distance
    assert e.length_shortest >= e.euclidean_distance == math.dist((e.start.x, e.start.y), (e.goal.x, e.goal.y))


def test_every_generated_episode_is_at_least_its_straight_line(built: Path) -> None:
    for e in load_episodes("test", episodes_dir=built):
        assert e.length_shortest >= e.euclidean_distance, e.key


def test_the_goal_field_below_the_straight_line_is_lifted() -> None:
    # test_012 easy candidate 42: FMM puts the goal 1.29 cm closer than the straight line (generator version 1
    # wrote that as length_shortest)
    house, grid = _REAL["test_012"], _REAL_GRIDS["test_012"]
    start = make_start(grid, "test", house, 42)
    e = make_candidate(grid, house, "test", start, 42, "easy").episode
    assert e is not None and e.episode_id == "test_012-easy-00042"
    fmm = sample_field(grid, start.field, (e.goal.x, e.goal.y))
    assert fmm < e.euclidean_distance - 0.01
    assert e.length_shortest == e.geodesic_distance == e.euclidean_distance
    assert e.info["generator_version"] == GENERATOR_VERSION


def test_episodes_of_another_generator_version_are_refused(built: Path, tmp_path: Path) -> None:
    for path in (built / "test").glob("*.json.gz"):
        eps = read_episode_file(path)
        if path.name.startswith("curved_hard"):
            eps = [dataclasses.replace(e, info={**e.info, "generator_version": GENERATOR_VERSION - 1}) for e in eps]
        write_episode_file(tmp_path / "test" / path.name, eps)
    assert len(load_episodes("test", curvatures=["straight"], episodes_dir=tmp_path)) == 3 * PER_CELL
    with pytest.raises(ValueError, match=f"generator version {GENERATOR_VERSION - 1}.*feudalnav episodes --split test"):
        load_episodes("test", episodes_dir=tmp_path)


def test_stale_subset_files_are_rebuilt_even_beside_fresh_full_files(
    built: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil
    import sys
    import types

    import sim_worker.house
    from sim_worker.episodes.splits import build_episodes, subset_dir

    fake = types.ModuleType("sim_worker.house.splits")
    fake.load_split = lambda split, houses_dir: list(HOUSES)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sim_worker.house.splits", fake)
    monkeypatch.setattr(sim_worker.house, "splits", fake, raising=False)
    shutil.copytree(built, tmp_path / "episodes")
    smoke = subset_dir(tmp_path / "episodes", "test", "smoke")
    for path in smoke.glob("*.json.gz"):
        write_episode_file(path, [dataclasses.replace(e, info={**e.info, "generator_version": 1}) for e in read_episode_file(path)])
    manifest = json.loads((smoke / "manifest.json").read_text())
    (smoke / "manifest.json").write_text(json.dumps({**manifest, "generator_version": 1}))
    with pytest.raises(ValueError, match="generator version 1"):
        load_episodes("test", subset="smoke", episodes_dir=tmp_path / "episodes")
    build_episodes("test", tmp_path / "houses", tmp_path / "episodes", subset="smoke", workers=1)
    assert load_episodes("test", subset="smoke", episodes_dir=tmp_path / "episodes") == load_episodes(
        "test", subset="smoke", episodes_dir=built
    )


def test_val_dev_subset_is_ten_per_cell_cut_like_the_test_subsets(tmp_path: Path) -> None:
    from api.episode_selection import EpisodeSelection, select_episodes
    from services.episodes import subset_size

    assert subset_size("val", "dev") == 10
    report = generate_split_episodes(HOUSES, "val", tmp_path, subset="dev", workers=1)
    assert report.shortfall == {} and {c: s.count for c, s in report.cells.items()} == {c: 10 for c in CELLS}
    dev_dir = tmp_path / "val" / "subsets" / "dev"
    alone = {p.name: p.read_bytes() for p in dev_dir.glob("*.json.gz")}
    assert len(alone) == 6
    dev = load_episodes("val", subset="dev", episodes_dir=tmp_path)
    assert len(dev) == 60 and len({e.key for e in dev}) == 60
    for i in range(0, 60, 10):  # spread over the houses, round-robin
        assert len({e.scene_id for e in dev[i : i + 10]}) == len(HOUSES)
    generate_split_episodes(HOUSES, "val", tmp_path, per_cell=12, workers=1)  # the full split writes dev too
    assert {p.name: p.read_bytes() for p in dev_dir.glob("*.json.gz")} == alone
    full = load_episodes("val", episodes_dir=tmp_path)
    assert [e.key for e in dev] == [e.key for i in range(0, 72, 12) for e in full[i : i + 10]]
    # the api reads the same 60 episodes in the same order (`submit --split val --subset dev`)
    assert [e.key for e in select_episodes(tmp_path, EpisodeSelection(split="val", subset="dev"))] == [e.key for e in dev]
    # dev is of val only: test gives final numbers, nothing is tuned on it
    with pytest.raises(ValueError, match="dev.*of val only"):
        generate_split_episodes(HOUSES, "test", tmp_path, subset="dev", workers=1)
    with pytest.raises(ValueError, match="dev.*of val only"):
        load_episodes("test", subset="dev", episodes_dir=tmp_path)
    assert not (tmp_path / "test" / "subsets" / "dev").exists()


def test_goal_is_the_followers_final_pose(built: Path) -> None:
    for e in load_episodes("test", curvatures=["curved"], difficulties=["hard"], episodes_dir=built):
        grid = GRIDS[e.scene_id]
        run = follow(grid, e.start, tuple(e.info["target"]), goal_radius=FOLLOWER_GOAL_RADIUS_M)
        assert run.reached and run.num_steps == e.info["follower_steps"]
        end = run.final_pose
        assert (end.x, end.y) == pytest.approx((e.goal.x, e.goal.y), abs=1e-9)
        assert math.cos(end.yaw - e.goal.yaw) == pytest.approx(1.0)


def test_generation_is_deterministic_to_the_byte(built: Path, tmp_path: Path) -> None:
    generate_split_episodes(HOUSES, "test", tmp_path, per_cell=PER_CELL, workers=1)
    for name in sorted(p.name for p in (built / "test").glob("*.json.gz")):
        assert (tmp_path / "test" / name).read_bytes() == (built / "test" / name).read_bytes(), name


def test_subset_built_alone_equals_subset_of_full_build(built: Path, tmp_path: Path) -> None:
    report = generate_split_episodes(HOUSES, "test", tmp_path, subset="smoke", workers=1)
    assert {c: s.count for c, s in report.cells.items()} == {c: 2 for c in CELLS}
    for name in sorted(p.name for p in (built / "test" / "subsets" / "smoke").iterdir()):
        alone = (tmp_path / "test" / "subsets" / "smoke" / name).read_bytes()
        assert alone == (built / "test" / "subsets" / "smoke" / name).read_bytes(), name
    full = load_episodes("test", episodes_dir=built)
    smoke = load_episodes("test", subset="smoke", episodes_dir=tmp_path)
    assert len(smoke) == 12
    for cell_eps in (smoke[i : i + 2] for i in range(0, 12, 2)):
        assert cell_eps[0].scene_id != cell_eps[1].scene_id  # spread over houses
    keys = {e.key for e in full}
    assert all(e.key in keys for e in smoke)


def test_resumed_generation_equals_fresh() -> None:
    house, grid = HOUSES[0], GRIDS[HOUSES[0].name]
    small = generate_house_episodes(house, "test", {c: 1 for c in CELLS}, grid=grid)
    resumed = HouseEpisodes.from_json(json.loads(json.dumps(small.to_json())))
    resumed = generate_house_episodes(house, "test", {c: 3 for c in CELLS}, state=resumed, grid=grid)
    fresh = generate_house_episodes(house, "test", {c: 3 for c in CELLS}, grid=grid)
    for c in CELLS:
        assert resumed.episodes[c] == fresh.episodes[c]
        assert [e.episode_id for e in interleave([small], c, 1)] == [fresh.episodes[c][0].episode_id]


def test_load_episodes_filters_and_errors(built: Path, tmp_path: Path) -> None:
    hard = load_episodes("test", difficulties=["hard"], episodes_dir=built)
    assert len(hard) == 2 * PER_CELL and {e.difficulty for e in hard} == {"hard"}
    with pytest.raises(ValueError, match="difficulties"):
        load_episodes("test", difficulties=["extreme"], episodes_dir=built)
    with pytest.raises(ValueError, match="subset"):
        load_episodes("test", subset="huge", episodes_dir=built)
    with pytest.raises(FileNotFoundError, match="feudalnav episodes"):
        load_episodes("val", episodes_dir=built)


def _write_raw(path: Path, data: object) -> Path:
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    return path


def test_bad_episode_files_name_the_field(built: Path, tmp_path: Path) -> None:
    rec = json.loads(gzip.decompress((built / "test" / "straight_easy.json.gz").read_bytes()))["episodes"][0]
    cases = {
        "goals": {k: v for k, v in rec.items() if k != "goals"},
        "start_position": {**rec, "start_position": [1.0, 2.0]},
        "info.curvature": {**rec, "info": {**rec["info"], "curvature": "wiggly"}},
        "length_shortest": {**rec, "length_shortest": -1.0},
    }
    for field_name, bad in cases.items():
        path = _write_raw(tmp_path / f"bad_{field_name}.json.gz", {"episodes": [bad]})
        with pytest.raises(EpisodeFormatError, match=field_name.replace(".", r"\.")):
            read_episode_file(path)
    with pytest.raises(EpisodeFormatError, match="'episodes' list"):
        read_episode_file(_write_raw(tmp_path / "top.json.gz", {"eps": []}))
    (tmp_path / "plain.json.gz").write_text("not gzip")
    with pytest.raises(EpisodeFormatError, match="not a gzipped JSON"):
        read_episode_file(tmp_path / "plain.json.gz")


def test_cli_builds_smoke_and_prints_the_cells(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sys
    import types

    import sim_worker.house
    from services.cli import main

    built_houses: list[str] = []
    fake = types.ModuleType("sim_worker.house.splits")

    served = list(HOUSES)

    def load_split(split: str, houses_dir: Path) -> list:
        if not built_houses:
            raise FileNotFoundError(f"no houses in {houses_dir}")
        return served

    def build_split(split: str, houses_dir: Path) -> None:
        built_houses.append(split)

    fake.load_split = load_split  # type: ignore[attr-defined]
    fake.build_split = build_split  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sim_worker.house.splits", fake)
    monkeypatch.setattr(sim_worker.house, "splits", fake, raising=False)

    argv = ["episodes", "--split", "test", "--subset", "smoke", "--data-dir", str(tmp_path), "--workers", "1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert built_houses == ["test"]
    for cell in CELLS:
        assert cell in out
    assert "total" in out and "time taken" in out
    assert len(load_episodes("test", subset="smoke", episodes_dir=tmp_path / "episodes")) == 12
    assert main(argv) == 0  # second time: files kept
    assert "nothing generated" in capsys.readouterr().out
    served[0] = apartment(HOUSES[0].name, seed=999)  # a changed house: only its episodes are rebuilt
    assert main(argv) == 0
    assert "generated 1 houses' streams" in capsys.readouterr().out
    smoke = load_episodes("test", subset="smoke", episodes_dir=tmp_path / "episodes")
    changed = [e for e in smoke if e.scene_id == HOUSES[0].name]
    assert changed and all(e.info["house_seed"] == 999 for e in changed)
