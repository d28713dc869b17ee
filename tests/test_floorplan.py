"""services.floorplan reads a house file into the geometry `feudalnav map` draws, without the sim room."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from services.floorplan import floor_plan, floor_plan_from_file, house_file, map_floor_colour, on_map
from sim_worker.house.schema import save_house
from sim_worker.house.splits import house_for
from sim_worker.house.topdown import map_frame


@pytest.mark.parametrize("name", ["test_000", "test_005", "val_003"])
def test_plan_equals_the_house_model_and_the_map(tmp_path: Path, name: str) -> None:
    house = house_for(name)
    path = save_house(house, tmp_path / name.rpartition("_")[0] / f"{name}.json")
    plan = floor_plan_from_file(path)
    assert house_file(tmp_path, name) == path
    assert len(plan.walls) == len(house.walls)
    for i, outline in enumerate(plan.walls):
        np.testing.assert_allclose(outline, house.wall_polygon(i))
    drawn = sorted((o for o in house.objects if on_map(o.position, o.size)), key=lambda o: o.blocks_motion)
    assert len(plan.objects) == len(drawn) and any(not o.blocks for o in plan.objects) == any(not o.blocks_motion for o in drawn)
    for got, want in zip(plan.objects, drawn):
        np.testing.assert_allclose(got.outline, want.footprint())
        assert got.blocks == want.blocks_motion
    frame = map_frame(house, 40.0)  # the map's frame: the same bounds and margin
    assert plan.bounds[0] == pytest.approx(frame.xmin) and plan.bounds[3] == pytest.approx(frame.ymax)
    assert [r.colour for r in plan.rooms] == [map_floor_colour(house.materials[r.floor].color) for r in house.rooms]
    assert len(plan.doors) == len(house.doors)


def test_gzipped_files_bad_files_and_names(tmp_path: Path) -> None:
    house = house_for("test_001")
    data = house.model_dump(mode="json")
    (tmp_path / "test").mkdir()
    (tmp_path / "test" / "h.json.gz").write_bytes(gzip.compress(json.dumps(data).encode()))
    assert floor_plan_from_file(house_file(tmp_path, "h")).walls == floor_plan(data).walls  # type: ignore[arg-type]
    assert house_file(tmp_path, "../etc/passwd") is None and house_file(tmp_path, "nope") is None
    with pytest.raises(ValueError, match="rooms"):
        floor_plan({"format": "feudalnav-house", "walls": []})
    with pytest.raises(ValueError, match="feudalnav-house"):
        floor_plan({"format": "other"})
