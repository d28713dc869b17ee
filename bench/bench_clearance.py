"""How well the depth image foretells a forward move's collision (agent_worker.feudalnav.clearance), offline.

Random poses on the free floor of the val houses (uniform over free cells within reach of an obstacle, where a
step can collide at all, random yaw): each pose is rendered, the clearance check is run at several corridor
half-widths, and the world's own forward move (sim_worker.world.motion) says whether the step collided, and
whether it was blocked (moved < 5 cm) or slid. Printed and recorded per half-width: the share of collisions
foretold (all, blocked, sliding) and the share of free moves turned aside for nothing; and how much each move
changed the frame (mean |depth change|) against BUMP_CHANGE_M, the check's bump threshold: full moves (>= 0.2 m)
should lie above it, moves of under 5 cm below. And the move's forward part as the frames show it
(agent_worker.feudalnav.unstuck.forward_progress) against the world's: how often a full step reads as stalled at
STALL_M, and how many of the moves that went under 10 cm along the heading read so. Closed-loop figures (what a
half-width does to success, SPL and collisions per episode) come from bench_dev.py; this says what the check sees.

    python bench/bench_clearance.py [--poses 3000] [--split val] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import machine_info, record  # noqa: E402
from agent_worker.feudalnav.clearance import BUMP_CHANGE_M, corridor_obstacles  # noqa: E402
from agent_worker.feudalnav.unstuck import forward_progress  # noqa: E402
from services.nav_types import Action, Pose  # noqa: E402
from sim_worker.house.splits import house_for, split_house_names  # noqa: E402
from sim_worker.world.env import HouseEnv  # noqa: E402
from sim_worker.world.motion import apply_action  # noqa: E402

HALF_WIDTHS = (0.10, 0.12, 0.15, 0.20)
REACH_M = 0.5  # free cells farther than this from any obstacle cannot collide in one 0.25 m step
BLOCKED_M = 0.05
STALL_M = 0.08  # the value clearance_stall_m was tried at


@dataclass(frozen=True)
class Probe:
    """One pose's forward move: what the world did, and what the check foretold at each half-width."""

    collided: bool
    moved: float
    change: float  # mean |depth change| between the frames before and after
    foretold: dict[str, bool]
    forward: float  # the move's displacement along the heading (m)
    progress: float | None  # forward_progress of the two frames (None: no usable depth)

    @property
    def blocked(self) -> bool:
        return self.collided and self.moved < BLOCKED_M


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=3000, help="poses in all, spread evenly over the split's houses")
    ap.add_argument("--split", default="val")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.poses < 1:
        raise SystemExit(f"--poses must be >= 1, got {args.poses}")
    rng = np.random.default_rng(args.seed)
    names = split_house_names(args.split)
    per_house = max(1, math.ceil(args.poses / len(names)))
    rows: list[Probe] = []
    t0 = time.perf_counter()
    for name in names:
        with HouseEnv(house_for(name)) as env:
            grid = env.grid
            near = grid.free & (ndimage.distance_transform_edt(grid.free) * grid.cell <= REACH_M)
            cells = np.argwhere(near)
            for i, j in cells[rng.choice(len(cells), size=min(per_house, len(cells)), replace=False)]:
                x, y = grid.cell_to_world(int(i), int(j))
                pose = Pose(x, y, float(rng.uniform(-math.pi, math.pi)))
                out = apply_action(grid, pose, Action.MOVE_FORWARD)
                depth = env.observe(pose).depth
                after = env.observe(out.pose).depth
                change = float(np.abs(after - depth).mean())
                forward = (out.pose.x - x) * math.cos(pose.yaw) + (out.pose.y - y) * math.sin(pose.yaw)
                rows.append(Probe(out.collided, out.moved, change,
                                  {f"{w:.2f}": bool(corridor_obstacles(depth, w).size) for w in HALF_WIDTHS},
                                  forward, forward_progress(depth, after)))
    seconds = time.perf_counter() - t0
    collided = [r for r in rows if r.collided]
    free = [r for r in rows if not r.collided]
    blocked = [r for r in collided if r.blocked]
    slid = [r for r in collided if not r.blocked]

    def share(group: list[Probe], key: str) -> float | None:
        return round(100.0 * sum(r.foretold[key] for r in group) / len(group), 1) if group else None

    table = {f"{w:.2f}": {"collisions_foretold_pct": share(collided, f"{w:.2f}"),
                          "blocked_foretold_pct": share(blocked, f"{w:.2f}"),
                          "sliding_foretold_pct": share(slid, f"{w:.2f}"),
                          "free_moves_turned_pct": share(free, f"{w:.2f}")} for w in HALF_WIDTHS}
    full = np.array([r.change for r in rows if r.moved >= 0.2])
    short = np.array([r.change for r in rows if r.moved < BLOCKED_M])

    def spread(v: np.ndarray) -> dict[str, object]:
        if not v.size:
            return {"moves": 0}
        return {"moves": int(v.size), "below_threshold": int((v < BUMP_CHANGE_M).sum()),
                "below_threshold_pct": round(100.0 * float((v < BUMP_CHANGE_M).mean()), 1),
                "change_percentiles_m": {str(q): round(float(np.percentile(v, q)), 4) for q in (0, 1, 5, 50, 95, 100)}}

    bumps = {"threshold_m": BUMP_CHANGE_M, "full_moves": spread(full), "moves_under_5cm": spread(short)}
    known = [r for r in rows if r.progress is not None]
    full_p = [r for r in known if r.forward >= 0.2]
    stalled_p = [r for r in known if r.forward < 0.1]
    stall = {"threshold_m": STALL_M, "moves": len(rows), "usable": len(known),
             "full_moves": len(full_p), "full_moves_read_stalled": sum(r.progress < STALL_M for r in full_p),
             "moves_under_10cm_forward": len(stalled_p),
             "moves_under_10cm_read_stalled": sum(r.progress < STALL_M for r in stalled_p),
             "median_abs_error_m": round(float(np.median([abs(r.progress - r.forward) for r in known])), 4) if known else None}
    print(f"{len(rows)} poses in {len(names)} {args.split} houses: {len(collided)} forward moves collide "
          f"({len(blocked)} blocked, {len(slid)} sliding), {seconds:.0f} s")
    print("| half-width m | collisions foretold % | blocked % | sliding % | free moves turned aside % |")
    print("|---|---|---|---|---|")
    for w, t in table.items():
        print(f"| {w} | {t['collisions_foretold_pct']} | {t['blocked_foretold_pct']} | {t['sliding_foretold_pct']} "
              f"| {t['free_moves_turned_pct']} |")
    for kind in ("full_moves", "moves_under_5cm"):
        print(f"{kind}: {bumps[kind]}")
    print(f"forward progress: {stall}")
    path = record("clearance", {"bump_change": bumps, "forward_progress": stall, "split": args.split,
                                "poses": len(rows), "seed": args.seed, "collided": len(collided),
                                "blocked": len(blocked), "sliding": len(slid), "seconds": round(seconds, 1),
                                "machine": machine_info(("pybullet",)), "by_half_width": table})
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
