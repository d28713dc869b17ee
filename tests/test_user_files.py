"""Nothing of a user's is overwritten: a generated split never replaces episode or house files it did not make.

Each way it used to happen: `feudalnav eval` / `feudalnav episodes` over episode files written by hand (no
manifest of the generator) or made from another set of houses, and `feudalnav houses` over a hand-made house
file. Each is refused before anything is written, with the ways out (another --data-dir, --force); --force
replaces; the generator's own stale files are still rebuilt (tests/test_episodes.py, tests/test_houses.py).
"""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import pytest

from services.cli import main
from services.episodes import read_episode_file
from sim_worker.episodes.generate import CELLS
from sim_worker.episodes.manifest import ForeignEpisodesError
from sim_worker.episodes.splits import build_episodes, generate_split_episodes, split_dir, subset_dir
from sim_worker.house.schema import load_house, save_house
from sim_worker.house.splits import ForeignHouseError, build_split, house_for
from tests.house_fixtures import apartment

HOUSES = [apartment(f"apt{i}", seed=100 + i) for i in range(3)]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("episodes")
    generate_split_episodes(HOUSES, "test", out, per_cell=2, workers=1)
    return out


@pytest.fixture
def fake_houses(monkeypatch: pytest.MonkeyPatch) -> None:
    """`build_episodes` reads the split's houses through sim_worker.house.splits: these three small ones."""
    import sim_worker.house

    fake = types.ModuleType("sim_worker.house.splits")
    fake.load_split = lambda split, houses_dir: list(HOUSES)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sim_worker.house.splits", fake)
    monkeypatch.setattr(sim_worker.house, "splits", fake, raising=False)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def users_files(built: Path, episodes: Path, *, manifest: dict | None) -> Path:
    """The smoke subset's episode files where a user put them, with `manifest` (None: none) beside them."""
    smoke = subset_dir(episodes, "test", "smoke")
    shutil.copytree(subset_dir(built, "test", "smoke"), smoke)
    (smoke / "manifest.json").unlink()
    if manifest is not None:
        (smoke / "manifest.json").write_text(json.dumps(manifest))
    return smoke


@pytest.mark.parametrize("how", ["hand-made", "other houses"])
def test_episode_files_it_did_not_make_are_refused_and_kept(how: str, built: Path, tmp_path: Path, fake_houses: None) -> None:
    episodes = tmp_path / "episodes"
    manifest = None if how == "hand-made" else {"generator_version": 2, "per_cell": 2, "houses": {"theirs_0": "x", "theirs_1": "y"}}
    smoke = users_files(built, episodes, manifest=manifest)
    before = snapshot(episodes)
    why = "no manifest of the episode generator" if how == "hand-made" else r"made from other houses \(theirs_0, theirs_1\)"
    with pytest.raises(ForeignEpisodesError, match=rf"{smoke}.*{why}.*another --data-dir, or pass --force"):
        build_episodes("test", tmp_path / "houses", episodes, subset="smoke", workers=1)
    assert snapshot(episodes) == before  # nothing written, nothing removed
    # --force replaces them with the generator's own
    build_episodes("test", tmp_path / "houses", episodes, subset="smoke", force=True, workers=1)
    assert json.loads((smoke / "manifest.json").read_text())["houses"].keys() == {h.name for h in HOUSES}


def test_the_full_split_refuses_too_and_the_generators_own_files_are_rebuilt(built: Path, tmp_path: Path, fake_houses: None) -> None:
    episodes = tmp_path / "episodes"
    shutil.copytree(built, episodes)
    full = split_dir(episodes, "test")
    (full / "manifest.json").unlink()  # the full split's files, now of unknown origin
    before = snapshot(episodes)
    with pytest.raises(ForeignEpisodesError, match=str(full)):
        build_episodes("test", tmp_path / "houses", episodes, per_cell=3, workers=1)
    assert snapshot(episodes) == before
    # the generator's own files of another size are rebuilt, as always
    shutil.rmtree(episodes)
    shutil.copytree(built, episodes)
    build_episodes("test", tmp_path / "houses", episodes, per_cell=3, workers=1)
    assert all(len(read_episode_file(full / f"{c}.json.gz")) == 3 for c in CELLS)


def test_eval_and_episodes_commands_refuse_with_the_ways_out(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The case of the issue: `feudalnav eval --split test --data-dir D` over episodes written into D by hand."""
    episodes = tmp_path / "data" / "episodes"
    users_files(built, episodes, manifest=None)
    before = snapshot(episodes)
    for argv in (["eval", "--agent", "random", "--split", "test", "--subset", "smoke", "--no-pictures"],
                 ["episodes", "--split", "test", "--subset", "smoke"]):
        assert main([*argv, "--data-dir", str(tmp_path / "data")]) == 2
        err = capsys.readouterr().err
        assert "were not generated from its houses" in err and "--data-dir" in err and "--force" in err, err
    assert snapshot(episodes) == before


def test_a_hand_made_house_file_is_refused_and_kept(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mine = apartment("val_003", seed=7)  # a house of the user's, under a name the generator also makes
    houses = tmp_path / "data" / "houses"
    path = houses / "val" / "val_003.json"
    path.parent.mkdir(parents=True)
    save_house(mine, path)
    before = path.read_bytes()
    with pytest.raises(ForeignHouseError, match=r"val_003\.json.*another --data-dir, or pass --force"):
        build_split("val", houses)
    assert path.read_bytes() == before and sorted(p.name for p in path.parent.iterdir()) == ["val_003.json"]
    assert main(["houses", "--split", "val", "--data-dir", str(tmp_path / "data")]) == 2
    err = capsys.readouterr().err
    assert "val_003.json" in err and "--force" in err, err
    assert path.read_bytes() == before
    build_split("val", houses, force=True)
    assert load_house(path) == house_for("val_003")
