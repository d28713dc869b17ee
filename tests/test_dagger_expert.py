"""bench/dagger_waynet.py's expert: the teleoperator re-planning from the agent's state toward unvisited rooms."""

from __future__ import annotations

import math
import sys

import numpy as np

from services.nav_types import Pose
from sim_worker.demos.teleop import TeleopConfig
from sim_worker.house.generator import generate_house
from sim_worker.world.camera_model import PinholeCamera
from sim_worker.world.navgrid import NavGrid
from tests.test_service_support import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import dagger_waynet  # noqa: E402

CLEAN = TeleopConfig(jitter_frac=0.0, hesitate_prob=0.0, detour_prob=0.0)


def _explorer():
    house = generate_house("train_t0", 500, "train")  # kitchen | living over a corridor; 2 bedrooms, bath above
    grid = NavGrid.from_house(house)
    cam = PinholeCamera(120, 90)
    op = dagger_waynet.explorer_class()(house, grid, cam, np.random.default_rng(0), CLEAN, fields={})
    return house, op


def _room(house, name: str) -> int:
    return next(k for k, r in enumerate(house.rooms) if r.name == name)


def _target_room(house, op) -> str:
    return next(r.name for r, p in zip(house.rooms, op._room_points) if (float(p[0]), float(p[1])) == op.target.xy)


def test_the_target_is_an_unvisited_room_other_than_the_one_it_stands_in() -> None:
    house, op = _explorer()
    depth = np.full((90, 120), 5.0, np.float32)
    pose = Pose(6.5, 2.0, math.pi / 2)  # in the living room, facing the corridor
    op.decide(pose, depth)
    first = _target_room(house, op)
    assert first != "living_0"
    # once the agent has been there, that room is not chosen again while others are unvisited
    op.state.visited_rooms.add(_room(house, first))
    op.decide(pose, depth)
    assert _target_room(house, op) not in (first, "living_0")


def test_a_turn_toward_a_room_costs_path_length() -> None:
    house, op = _explorer()
    kitchen, bedroom = _room(house, "kitchen_0"), _room(house, "bedroom_1")
    facing_kitchen = Pose(4.6, 5.2, math.pi)  # in the corridor, looking west (toward the kitchen's door side)
    facing_east = Pose(4.6, 5.2, 0.0)
    ahead = op._room_cost(kitchen, facing_kitchen)
    behind = op._room_cost(kitchen, facing_east)
    assert behind > ahead + 1.0  # about TURN_COST_M x pi apart, the path itself is the same
    assert math.isfinite(op._room_cost(bedroom, facing_east))
