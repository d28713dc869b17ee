"""Render + step time per resolution and renderer, and house generation time, on one pinned core.

Poses are sampled on the free floor of test-split houses (navigation grid, body radius 0.1 m); one step is
the motion update (`apply_action`) plus one RGB-D render, as in an episode. The process is pinned to a
single core and never imports torch. Prints a table and records the machine and the figures in
bench/results/render.json (or --out). Both wall-clock and thread CPU time are recorded: on a shared machine
the CPU time is the better estimate of what one free core takes.
Run: python bench/bench_render.py [--houses 3] [--poses 40] [--renderers tiny,egl]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import machine_info  # noqa: E402

RESOLUTIONS = [(120, 90), (128, 96), (160, 120), (320, 240), (640, 480)]  # 120x90 is the default


def pin_one_core() -> int | None:
    """Pin this process to one core it may run on; returns the core (None where unsupported)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def machine(core: int | None) -> dict[str, object]:
    return machine_info(("numpy", "pybullet"), pinned_core=core)


def reference_scene_cpu_ms(texture: Path, frames: int = 60) -> float:
    """TinyRenderer 160x120 on a fixed scene of 71 textured boxes, in thread CPU ms per frame.

    A yardstick that does not depend on the house generator, for comparing runs and machines (REFERENCE.md
    section 4 quotes 5.9 ms for a scene of 71 textured boxes, not necessarily this one).
    """
    import math

    import pybullet

    cid = pybullet.connect(pybullet.DIRECT)
    try:
        tex = pybullet.loadTexture(str(texture), physicsClientId=cid)
        rng = np.random.default_rng(1)
        for _ in range(71):
            half = rng.uniform(0.1, 0.6, 3).tolist()
            vs = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            body = pybullet.createMultiBody(0, -1, vs, [float(rng.uniform(1, 8)), float(rng.uniform(-4, 4)), half[2]],
                                            physicsClientId=cid)
            pybullet.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=cid)
        view = pybullet.computeViewMatrix([0, 0, 1.25], [1, 0, 1.25], [0, 0, 1])
        vfov = math.degrees(2 * math.atan(math.tan(math.radians(60)) * 0.75))
        proj = pybullet.computeProjectionMatrixFOV(vfov, 4 / 3, 0.05, 30.0)
        pybullet.getCameraImage(160, 120, view, proj, renderer=pybullet.ER_TINY_RENDERER, physicsClientId=cid)
        c = time.thread_time()
        for _ in range(frames):
            pybullet.getCameraImage(160, 120, view, proj, renderer=pybullet.ER_TINY_RENDERER, physicsClientId=cid)
        return (time.thread_time() - c) / frames * 1e3
    finally:
        pybullet.disconnect(cid)


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Silence C-level prints on fd 1 (the EGL plugin prints its GL strings on every load)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--houses", type=int, default=3, help="test houses to sample poses in")
    ap.add_argument("--poses", type=int, default=40, help="poses per house")
    ap.add_argument("--renderers", default="tiny,egl", help="comma-separated; egl is skipped when its probe fails")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "render.json")
    args = ap.parse_args()
    if args.houses < 1 or args.poses < 1:
        ap.error("--houses and --poses must be >= 1")

    core = pin_one_core()
    from services.nav_types import Action
    from sim_worker.house.splits import house_for, split_house_names
    from sim_worker.world.motion import apply_action
    from sim_worker.world.navgrid import NavGrid
    from sim_worker.world.render import DEFAULT_RESOLUTION, HouseRenderer, probe_egl, visible_rooms

    names = split_house_names("test")
    gen_s = []
    for name in names:  # every test house: generation is part of building a split
        t = time.perf_counter()
        house_for(name)
        gen_s.append(time.perf_counter() - t)
    houses = [house_for(n) for n in names[: args.houses]]

    rng = np.random.default_rng(0)
    samples = []
    for h in houses:
        grid = NavGrid.from_house(h)
        for _ in range(args.poses):
            x, y = grid.sample_free(rng)
            samples.append((h, grid, float(x), float(y), float(rng.uniform(-np.pi, np.pi))))
    actions = [Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT]

    renderers = [r for r in args.renderers.split(",") if r]
    egl_ok = probe_egl() if "egl" in renderers else None
    if egl_ok is False:
        renderers.remove("egl")
    rows = []
    from services.nav_types import Pose

    for renderer in renderers:
        for w, hgt in RESOLUTIONS:
            render_ms, step_ms, build_s, tris, rooms_drawn = [], [], [], [], []
            render_cpu_ms, step_cpu_ms = [], []
            for h in houses:
                t = time.perf_counter()
                with quiet_stdout():
                    r = HouseRenderer(h, w, hgt, renderer=renderer)
                build_s.append(time.perf_counter() - t)
                tris.append(r.triangles)
                with r:
                    mine = [s for s in samples if s[0] is h]
                    r.render(Pose(mine[0][2], mine[0][3], mine[0][4]))  # warm-up
                    for k, (_, grid, x, y, yaw) in enumerate(mine):
                        pose = Pose(x, y, yaw)
                        c0, t0 = time.thread_time(), time.perf_counter()
                        out = apply_action(grid, pose, actions[k % 3])
                        c1, t1 = time.thread_time(), time.perf_counter()
                        r.render(out.pose)
                        c2, t2 = time.thread_time(), time.perf_counter()
                        render_ms.append((t2 - t1) * 1e3)
                        step_ms.append((t2 - t0) * 1e3)
                        render_cpu_ms.append((c2 - c1) * 1e3)
                        step_cpu_ms.append((c2 - c0) * 1e3)
                        seen = visible_rooms(h, out.pose)
                        rooms_drawn.append(len(h.rooms) if seen is None or renderer != "tiny" else len(seen))
            rows.append({
                "renderer": renderer, "width": w, "height": hgt,
                "render_ms_mean": statistics.fmean(render_ms), "render_ms_median": statistics.median(render_ms),
                "render_ms_p95": float(np.percentile(render_ms, 95)),
                "step_ms_mean": statistics.fmean(step_ms), "step_ms_median": statistics.median(step_ms),
                "render_cpu_ms_mean": statistics.fmean(render_cpu_ms), "step_cpu_ms_mean": statistics.fmean(step_cpu_ms),
                "build_s_mean": statistics.fmean(build_s), "triangles_mean": statistics.fmean(tris),
                "rooms_drawn_mean": statistics.fmean(rooms_drawn), "poses": len(render_ms),
            })

    from sim_worker.house.schema import Material
    from sim_worker.house.textures import default_texture_dir, texture_file

    ref_tex = texture_file(Material(kind="wood", color=[0.6, 0.45, 0.3], accent=[0.4, 0.3, 0.2], seed=1), default_texture_dir())
    ref_ms = reference_scene_cpu_ms(ref_tex)
    assert "torch" not in sys.modules, "the render benchmark must stay torch-free"
    result = {
        "machine": machine(core),
        "default_resolution": list(DEFAULT_RESOLUTION),
        "egl_probe": egl_ok,
        "reference_scene_71_boxes_160x120_cpu_ms": ref_ms,
        "houses": [h.name for h in houses],
        "house_generation_ms": {"mean": statistics.fmean(gen_s) * 1e3, "max": max(gen_s) * 1e3, "houses": len(gen_s)},
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")

    m = result["machine"]
    print(f"machine: {m['cpu']} ({m['cores']} cores, pinned to core {m['pinned_core']}), python {m['python']}, "
          f"pybullet {m['pybullet']}, load {m['load_average_1min']}")
    gen = result["house_generation_ms"]
    print(f"house generation: {gen['mean']:.0f} ms mean, {gen['max']:.0f} ms max over {gen['houses']} test houses")
    print("wall = elapsed time; cpu = this thread's CPU time (what a free core would take when the machine is shared)")
    print(f"{'renderer':<9}{'resolution':>11}{'render wall':>12}{'p95':>7}{'step wall':>10}{'render cpu':>11}{'step cpu':>9}"
          f"{'build s':>8}{'tris':>6}{'rooms':>6}")
    for row in rows:
        print(f"{row['renderer']:<9}{str(row['width']) + 'x' + str(row['height']):>11}{row['render_ms_mean']:>12.2f}"
              f"{row['render_ms_p95']:>7.1f}{row['step_ms_mean']:>10.2f}{row['render_cpu_ms_mean']:>11.2f}{row['step_cpu_ms_mean']:>9.2f}"
              f"{row['build_s_mean']:>8.2f}{row['triangles_mean']:>6.0f}{row['rooms_drawn_mean']:>6.1f}")
    print(f"reference scene (71 textured boxes, tiny 160x120): {ref_ms:.2f} cpu ms per frame")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
