"""DAgger for WayNet (issue 24, item 2): the agent drives, a simulated teleoperator labels.

WayNet learns from demonstrations, where every frame is a state the teleoperator itself reached; in closed loop the
agent sees states no demonstration visits (facing a wall after an escape, back in a room it has seen), and its
waypoint there is WayNet's guess. DAgger closes that gap: run FeudalNav in the train houses on image-goal episodes
(the NRNS protocol's train split), and at every step ask a teleoperator shadowing the agent's poses (it tracks the
rooms visited, keeps a target and plans the comfortable path from wherever the agent is) where it would click; keep
the agent's WayNet input (the view and its own memory proxy map) with that click, then fine-tune the committed WayNet
on those pairs. Two experts: `teleop`, the demonstrations' own operator (sim_worker.demos.teleop) without its noise,
and `explorer` (explorer_class), which re-plans its target from the agent's state.

  feudalnav houses --split train && feudalnav episodes --split train --subset standard
  python bench/dagger_waynet.py collect --out data/dagger/round2 [--expert explorer] [--per-cell 0:25 --step 4
         --offset 0] [--every 3] [--processes 2] [--option checkpoint=DIR]   (the rollout policy's options)
  python bench/dagger_waynet.py train --data data/dagger/round2 [more rounds] --out data/dagger/ck2 [--epochs 3]
         [--lr 3e-4] [--reasons path ...]

`collect` is resumable (one shard per house; a house whose shard exists is skipped). `train` writes a copy of the
checkpoint with the fine-tuned `waynet_rgbd_mpm.pt` (fp16) and `dagger.json` (data, recipe, held-out click error
before and after: the expert's labels on the agent's own states in every 8th train house). Both record into
bench/results/dagger_waynet.json. Judge a checkpoint in closed loop: `python bench/bench_dev.py --label L
--checkpoint data/dagger/ck2`; what the rounds gave is in agent_worker/README.md ("Tried on val").
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import RESULTS_DIR, machine_info, record  # noqa: E402

from services.episodes import Episode, episode_seed, parse_per_cell, per_cell_range, read_episode_file  # noqa: E402
from services.settings import CommonSettings  # noqa: E402
from services.signals import die_with_parent  # noqa: E402

VARIANT = "rgbd_mpm"  # the default WayNet (AgentOptions: waynet_input rgbd, mpm True)
HELD_OUT_EVERY = 8  # train houses whose index is a multiple of this are held out of fine-tuning


def _held_out(scene_id: str) -> bool:
    return int(scene_id.rsplit("_", 1)[1]) % HELD_OUT_EVERY == 0


# ---- the expert ---------------------------------------------------------------------------------------------
def explorer_class() -> type:
    """The teleoperator re-planning from the agent's state: its target is the unvisited room whose comfortable path
    from here is cheapest once the turn toward it is counted (TURN_COST_M per radian of the path's first metre's
    bearing), switched only when another is cheaper by SWITCH_MARGIN_M. The demos' operator keeps a target drawn at
    random until it gets there; shadowing an agent that does not follow it, that target is mostly behind the agent
    (two thirds of its clicks say "turn round", round 1), which no view or map can tell WayNet."""
    from sim_worker.demos.paths import comfort_field, path_ahead
    from sim_worker.demos.teleop import Teleoperator
    from sim_worker.world.follower import descent_pointers
    from sim_worker.world.motion import wrap_angle

    class Explorer(Teleoperator):
        TURN_COST_M = 2.0
        SWITCH_MARGIN_M = 0.5

        def __init__(self, *a: Any, fields: dict[int, tuple[np.ndarray, np.ndarray]], **kw: Any) -> None:
            super().__init__(*a, **kw)
            self._fields = fields  # per room: (field, pointers), shared by the episodes of a house

        def _room_cost(self, k: int, pose: Any) -> float:
            if k not in self._fields:
                fld = comfort_field(self.grid, self._room_points[k], self._clearance, self.cfg.comfort_clearance_m)
                self._fields[k] = (fld, descent_pointers(fld))
            fld, ptr = self._fields[k]
            cost = self._field_at(fld, pose)
            if not math.isfinite(cost):
                return math.inf
            chain = path_ahead(self.grid, fld, ptr, self._room_points[k], pose, 1.5)
            if len(chain) == 0:
                return cost
            d = np.hypot(chain[:, 0] - pose.x, chain[:, 1] - pose.y)
            far = np.flatnonzero(d >= 1.0)
            q = chain[int(far[0]) if len(far) else -1]
            bearing = wrap_angle(math.atan2(q[1] - pose.y, q[0] - pose.x) - pose.yaw)
            return cost + self.TURN_COST_M * abs(bearing)

        def _best_room(self, pose: Any, exclude: tuple[float, float] | None = None) -> tuple[int, float] | None:
            here = self._room_of((pose.x, pose.y))
            rooms = [k for k in range(len(self.house.rooms)) if k != here and k not in self.state.visited_rooms]
            if not rooms:
                rooms = [k for k in range(len(self.house.rooms)) if k != here]
            costs = [(self._room_cost(k, pose), k) for k in rooms if self._room_points[k] != exclude]
            costs = [c for c in costs if math.isfinite(c[0])]
            return (min(costs)[1], min(costs)[0]) if costs else None

        def _set_room(self, k: int, pose: Any) -> None:
            fld, ptr = self._fields[k]
            self.aim_at(self._room_points[k], f"room:{self.house.rooms[k].name}", fld, ptr, pose)

        def _new_target(self, pose: Any) -> None:
            best = self._best_room(pose, exclude=self.target.xy if self.target is not None else None)
            if best is None:
                super()._new_target(pose)
            else:
                self._set_room(best[0], pose)

        def decide(self, pose: Any, depth: np.ndarray) -> Any:
            best = self._best_room(pose)
            if best is not None:
                cur = next((k for k, p in enumerate(self._room_points)
                            if self.target is not None and (float(p[0]), float(p[1])) == self.target.xy), None)
                here = self._room_of((pose.x, pose.y))
                visited = self.state.visited_rooms
                stale = cur is None or cur == here or (cur in visited and best[0] not in visited)
                if cur != best[0] and (stale or best[1] < self._room_cost(cur, pose) - self.SWITCH_MARGIN_M):
                    self._set_room(best[0], pose)
            return super().decide(pose, depth)

    return Explorer


# ---- collect ------------------------------------------------------------------------------------------------
def _collect_house(job: tuple[str, list[Episode], str, str, int, dict[str, Any], str]) -> str:
    """Run the agent on one house's episodes; write its shard (npz) atomically."""
    scene_id, episodes, houses_dir, out, every, options, expert_kind = job
    from agent_worker.feudalnav.agent import make_agent
    from sim_worker.demos.teleop import Teleoperator, TeleopConfig
    from sim_worker.evaluation.loop import run_episode
    from sim_worker.world.camera_model import PinholeCamera
    from sim_worker.world.env import EnvCache

    expert = TeleopConfig(jitter_frac=0.0, hesitate_prob=0.0, detour_prob=0.0)  # the clean intent, no noise
    explorer = explorer_class() if expert_kind == "explorer" else None
    fields: dict[int, Any] = {}
    cache = EnvCache(Path(houses_dir), capacity=1)
    rows: dict[str, list[Any]] = {k: [] for k in ("rgb", "depth", "crop", "click", "agent_xy", "reason", "episode",
                                                  "step", "dist_goal", "pose")}
    try:
        env = cache.env(scene_id)
        for ep in episodes:
            agent = make_agent(**options)
            seed = episode_seed(0, ep.key)
            teleop: list[Any] = []

            def after_act(step: int, obs: Any, ep: Episode = ep, seed: int = seed) -> None:
                if not teleop:
                    cam = PinholeCamera(obs.rgb.shape[1], obs.rgb.shape[0])
                    rng = np.random.default_rng(seed)
                    teleop.append(Teleoperator(env.house, env.grid, cam, rng, expert) if explorer is None
                                  else explorer(env.house, env.grid, cam, rng, expert, fields=fields))
                op = teleop[0]
                pose = env.pose
                d = op.decide(pose, obs.depth)  # every step: the operator tracks rooms and progress from the poses
                if step % every or agent.last is None:
                    return
                h, w = obs.depth.shape[:2]
                rows["rgb"].append(obs.rgb.astype(np.uint8))
                rows["depth"].append(obs.depth.astype(np.float16))
                rows["crop"].append(np.round(agent.mpm.render_crop(None) * 255).astype(np.uint8))
                rows["click"].append((d.click[0] / w, d.click[1] / h))
                rows["agent_xy"].append(agent.last.waynet_waypoint)
                rows["reason"].append(d.reason)
                rows["episode"].append(ep.key)
                rows["step"].append(step)
                rows["dist_goal"].append(math.hypot(pose.x - ep.goal.x, pose.y - ep.goal.y))
                rows["pose"].append((pose.x, pose.y, pose.yaw))

            run_episode(env, ep, agent, seed=seed, after_act=after_act)
    finally:
        cache.close()
    path = Path(out) / f"{scene_id}.npz"
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, rgb=np.stack(rows["rgb"]), depth=np.stack(rows["depth"]), crop=np.stack(rows["crop"]),
                        click=np.array(rows["click"], np.float32), agent_xy=np.array(rows["agent_xy"], np.float32),
                        reason=np.array(rows["reason"]), episode=np.array(rows["episode"]),
                        step=np.array(rows["step"], np.int32), dist_goal=np.array(rows["dist_goal"], np.float32),
                        pose=np.array(rows["pose"], np.float32).reshape(-1, 3))
    os.replace(tmp, path)
    return scene_id


def collect(args: argparse.Namespace) -> None:
    data = CommonSettings().data_dir
    eps_dir = data / "episodes" / "train" / "subsets" / "standard"
    episodes = [e for f in sorted(eps_dir.glob("*.json.gz")) for e in read_episode_file(f)]
    if not episodes:
        raise SystemExit(f"no train episodes in {eps_dir}: run `feudalnav episodes --split train --subset standard`")
    a, b = parse_per_cell(args.per_cell)
    index: dict[tuple[str, str], int] = {}
    chosen = []
    for e in per_cell_range(episodes, 0, 10**9):  # every args.step-th of each cell: more houses than a prefix
        k = index[(e.curvature, e.difficulty)] = index.get((e.curvature, e.difficulty), -1) + 1
        if k % args.step == args.offset and a <= k // args.step < b:
            chosen.append(e)
    by_house: dict[str, list[Episode]] = {}
    for e in chosen:
        by_house.setdefault(e.scene_id, []).append(e)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [h for h in sorted(by_house) if not (out / f"{h}.npz").is_file()]
    options = {"threads": 1, **dict(kv.split("=", 1) for kv in args.option)}
    print(f"{len(chosen)} episodes in {len(by_house)} houses; {len(todo)} houses to run", flush=True)
    t0 = time.perf_counter()
    jobs = [(h, by_house[h], str(data / "houses" / "train"), str(out), args.every, options, args.expert) for h in todo]
    with multiprocessing.get_context("spawn").Pool(args.processes, initializer=die_with_parent,
                                                   initargs=(os.getpid(),)) as pool:
        for n, h in enumerate(pool.imap_unordered(_collect_house, jobs), 1):
            print(f"  {h} done ({n}/{len(jobs)}, {time.perf_counter() - t0:.0f} s)", flush=True)
    meta = {"expert": args.expert, "episodes": len(chosen), "houses": len(by_house), "per_cell": args.per_cell,
            "step": args.step, "offset": args.offset, "every": args.every,
            "options": options, "seconds_this_call": round(time.perf_counter() - t0, 1), "machine": machine_info()}
    (out / "collect.json").write_text(json.dumps(meta, indent=1) + "\n")
    record_round(out)


def _merge_result(kind: str, name: str, report: dict[str, Any]) -> None:
    """bench/results/dagger_waynet.json keeps every round and checkpoint recorded so far."""
    path = RESULTS_DIR / "dagger_waynet.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    body = {k: old.get(k, {}) for k in ("rounds", "runs")}
    body[kind] = {**body[kind], name: report}
    record("dagger_waynet", body)


def record_round(out: Path) -> None:
    """The round's collect.json with what its labels say: pairs, the expert's reasons, its click against the
    agent's own waypoint (image pixels)."""
    d = _load(out)
    h, w = d["depth"].shape[1:3]
    err = np.linalg.norm((d["agent_xy"] - d["click"]) * (w, h), axis=1)
    reasons, counts = np.unique(d["reason"], return_counts=True)
    meta = json.loads((out / "collect.json").read_text())
    _merge_result("rounds", out.name, {**meta, "pairs": int(len(err)),
                                       "reasons": {str(r): int(c) for r, c in zip(reasons, counts)},
                                       "agent_vs_expert_median_px": round(float(np.median(err)), 2)})


# ---- train --------------------------------------------------------------------------------------------------
def _load(data: Path) -> dict[str, np.ndarray]:
    shards = sorted(p for p in data.glob("*.npz") if not p.name.endswith(".tmp.npz"))
    if not shards:
        raise SystemExit(f"no shards in {data}: run `collect` first")
    parts = [dict(np.load(p)) for p in shards]
    for p, part in zip(shards, parts):
        part["house"] = np.full(len(part["click"]), p.stem)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _inputs(d: dict[str, np.ndarray], idx: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    from agent_worker.nn.inputs import rgbd_tensor_array

    out = []
    for k in idx:
        rgbd = rgbd_tensor_array(d["rgb"][k], d["depth"][k].astype(np.float32), size)
        crop = d["crop"][k].astype(np.float32) / 255.0
        crop = np.stack([cv2.resize(ch, size, interpolation=cv2.INTER_LINEAR) for ch in crop])
        out.append(np.concatenate([rgbd, crop]))
    return np.stack(out).astype(np.float32)


def _median_px(net: Any, d: dict[str, np.ndarray], idx: np.ndarray, size: tuple[int, int]) -> dict[str, float]:
    import torch

    from services.det_rule import det_action

    net.eval()
    preds = []
    with torch.no_grad():
        for s in range(0, len(idx), 64):
            preds.append(net(torch.from_numpy(_inputs(d, idx[s:s + 64], size))).numpy())
    p = np.concatenate(preds)
    h, w = d["depth"].shape[1:3]
    err = np.linalg.norm((p - d["click"][idx]) * (w, h), axis=1)
    agree = np.mean([det_action((p[j, 0] * w, p[j, 1] * h), d["depth"][k].astype(np.float32), w, h)
                     == det_action((d["click"][k, 0] * w, d["click"][k, 1] * h), d["depth"][k].astype(np.float32), w, h)
                     for j, k in enumerate(idx)])
    return {"median_px": float(np.median(err)), "mean_px": float(err.mean()), "det_agreement": float(agree),
            "frames": int(len(idx))}


def train(args: argparse.Namespace) -> None:
    import torch

    from agent_worker.feudalnav.models import load_state
    from agent_worker.nn.manifest import MANIFEST, WeightsManifest
    from agent_worker.nn.waynet import X_BINS, Y_BINS, WayNet, WayNetVariant
    from agent_worker.training.base import optimizer_step
    from agent_worker.training.policy import mirror_batch

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)  # WayNet's dropout
    src = Path(args.checkpoint)
    manifest = WeightsManifest.load(src / MANIFEST)
    head = manifest.waynet_head
    size = manifest.image_size
    net = WayNet(WayNetVariant.from_name(VARIANT), manifest.width, head=head["kind"], image_size=size,
                 nx=int(head.get("x_bins", X_BINS)), ny=int(head.get("y_bins", Y_BINS)))
    load_state(net, src / f"waynet_{VARIANT}.pt")
    net.to(memory_format=torch.contiguous_format)
    d = {}
    for folder in args.data:
        part = _load(Path(folder))
        d = part if not d else {k: np.concatenate([d[k], part[k]]) for k in d}
    held = np.array([_held_out(h) for h in d["house"]])
    keep = np.isin(d["reason"], args.reasons) if args.reasons else np.ones(len(held), bool)
    train_idx, val_idx = np.flatnonzero(~held & keep), np.flatnonzero(held & keep)
    print(f"{len(train_idx)} train pairs, {len(val_idx)} held out ({len(set(d['house'][held]))} houses)", flush=True)
    before = _median_px(net, d, val_idx, size)
    agent_err = np.linalg.norm((d["agent_xy"][val_idx] - d["click"][val_idx]) * d["depth"].shape[2:0:-1], axis=1)
    print(f"held out before: {before}; the agent's own (hysteresis-decoded) waypoint: "
          f"{float(np.median(agent_err)):.1f} px median", flush=True)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.epochs * (len(train_idx) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, total_steps=max(1, steps), pct_start=0.15)
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    clicks = torch.from_numpy(d["click"])
    widths = torch.full((args.batch,), float(d["depth"].shape[2]))
    curve, t0 = [], time.perf_counter()
    for epoch in range(args.epochs):
        net.train()
        perm = rng.permutation(train_idx)
        total, n = 0.0, 0
        for s in range(0, len(perm) - args.batch + 1, args.batch):
            b = perm[s:s + args.batch]
            flip = torch.rand(len(b), generator=gen) < 0.5  # left-right symmetry, as stage_waynet trains
            x, y = mirror_batch(torch.from_numpy(_inputs(d, b, size)), clicks[b], widths[:len(b)], flip)
            total, n = total + optimizer_step(net.loss(net.logits(x), y), opt, sched), n + 1
        ev = _median_px(net, d, val_idx, size)
        curve.append({"epoch": epoch + 1, "loss": total / max(n, 1), **ev})
        print(f"epoch {epoch + 1}: loss {total / max(n, 1):.3f}, held out {ev} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(src, out, ignore=shutil.ignore_patterns("_work"))
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()},
               out / f"waynet_{VARIANT}.pt")
    report = {"data": [str(p) for p in args.data], "pairs": int(len(d["click"])), "train_pairs": int(len(train_idx)),
              "held_out_pairs": int(len(val_idx)), "held_out_every": HELD_OUT_EVERY, "from": str(src),
              "recipe": {"reasons": args.reasons, "epochs": args.epochs, "lr": args.lr, "batch": args.batch,
                         "seed": args.seed, "flip": True},
              "held_out_before": before, "agent_waypoint_median_px": float(np.median(agent_err)), "epochs": curve,
              "seconds": round(time.perf_counter() - t0, 1), "machine": machine_info()}
    (out / "dagger.json").write_text(json.dumps(report, indent=1) + "\n")
    _merge_result("runs", out.name, report)
    print(f"wrote {out}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--out", required=True)
    c.add_argument("--per-cell", default="0:25")
    c.add_argument("--every", type=int, default=3)
    c.add_argument("--step", type=int, default=1, help="take every STEP-th episode of a cell (--per-cell counts those)")
    c.add_argument("--offset", type=int, default=0, help="... starting at this one")
    c.add_argument("--processes", type=int, default=2)
    c.add_argument("--expert", choices=("teleop", "explorer"), default="explorer",
                   help="teleop: the demos' operator shadowing the agent (round 1); explorer: explorer_class()")
    c.add_argument("--option", action="append", default=[], help="agent option KEY=VALUE (the rollout policy)")
    t = sub.add_parser("train")
    t.add_argument("--data", nargs="+", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--checkpoint", default=str(Path(__file__).resolve().parents[1] / "agent_worker" / "weights"))
    t.add_argument("--epochs", type=int, default=3)
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--reasons", nargs="*", default=[],
                   help="keep only the teleoperator's clicks of these reasons (sim_worker.demos.teleop.REASONS)")
    args = ap.parse_args()
    collect(args) if args.cmd == "collect" else train(args)


if __name__ == "__main__":
    main()
