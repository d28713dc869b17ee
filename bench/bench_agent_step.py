"""FeudalNav's step against the forward passes of its networks, measured side by side in one run.

On rendered views along random walks of a few test episodes (120x90, the evaluation camera), one torch thread:
- act(): the whole agent step (resize, encoder + imitator, MPM update and crop, WayNet, goal matching, worker);
- the bare forward passes at batch 1 on the same inputs: the encoder (ResNet-18, 128x96), WayNet (ResNet-18,
  7 channels), the goal head, the worker; their sum is the networks' cost, and act / sum the agent's overhead;
- ORB goal matching alone (the matcher=orb path), for comparison;
- a bare ResNet-18 forward at the same size, the guide's reference unit;
- the same act() with `backend=onnx` (agent_worker/nn/backends.py: ONNX Runtime on graphs exported from the same
  weights) and its networks' forward passes through ONNX Runtime: act_onnx / act is issue 27's figure (<= 0.6);
- the same act() with `backend=onnx-int8` (WayNet quantized from the weights' int8 ranges: agent_worker/nn/int8.py);
- act_batch over 1..3 episodes at once on each backend (batchB_BACKEND, ms per step): what the agent worker's
  batches cost per step at the sizes the service reaches (bench_service_backends.py: about 2.3).
Interleaves the measurements in rounds so that this VM's drifting speed affects each alike; medians over rounds.
Records to bench/results/agent_step.json.

Run: python bench/bench_agent_step.py [--checkpoint DIR] [--rounds 5] [--steps 40]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_feudalnav import walk_views  # noqa: E402
from benchlib import machine_info, record  # noqa: E402

from services.agent_options import INFERENCE_BACKENDS as BACKENDS  # noqa: E402
from services.settings import CommonSettings  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=40, help="views per round")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np
    import torch

    from agent_worker.feudalnav.agent import _depth_grid, make_agent
    from agent_worker.nn.inputs import rgbd_tensor_array
    from agent_worker.perception.matching import Matcher
    from agent_worker.nn.goalnet import encode_views
    from agent_worker.nn.resnet import ResNet18
    from sim_worker.episodes.splits import build_episodes, load_episodes

    torch.set_num_threads(1)
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes("test", settings.houses_dir, settings.episodes_dir, subset="smoke")
    episodes = load_episodes("test", subset="smoke", episodes_dir=settings.episodes_dir)[:3]
    streams = walk_views(settings.houses_dir, episodes, args.steps)
    extra = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    agent = make_agent(**extra, threads=1, backend="torch")
    onnx_agent = make_agent(**extra, threads=1, backend="onnx")
    int8_agent = make_agent(**extra, threads=1, backend="onnx-int8")
    m, mo = agent.models, onnx_agent.models.nets
    size = m.image_size
    bare = ResNet18(3, 0, m.manifest.width).eval().to(memory_format=torch.channels_last)
    orb = Matcher(m.calibration, max_side=m.manifest.match_side)
    goal_feats = [orb.features(g.rgb) for g, _ in streams]
    views = [v for _, vs in streams for v in vs]
    arrs = [torch.from_numpy(rgbd_tensor_array(v.rgb, v.depth, size)[None]) for v in views]
    way_in = [torch.cat([a, torch.zeros(1, 3, size[1], size[0])], 1) for a in arrs]
    depth = [torch.from_numpy(_depth_grid(v.depth, m.manifest.depth_grid)[None]) for v in views]

    def act_all(a: Any) -> float:
        """ms per act() over every stream, each from its reset."""
        t0 = time.perf_counter()
        for goal, vs in streams:
            a.reset(goal, seed=0)
            for v in vs:
                a.act(v)
        return 1000 * (time.perf_counter() - t0) / len(views)

    def batched(backend: str, b: int) -> float:
        """ms per step of act_batch over b episodes at once (the agent worker's batches), each on its own stream."""
        group = [make_agent(**extra, threads=1, backend=backend) for _ in range(b)]
        for a, (goal, _) in zip(group, streams):
            a.reset(goal, seed=0)
        t0 = time.perf_counter()
        for t in range(args.steps):
            type(group[0]).act_batch(group, [vs[t] for _, vs in streams[:b]])
        return 1000 * (time.perf_counter() - t0) / (args.steps * b)

    def timed(fn: Any) -> float:
        t0 = time.perf_counter()
        for k in range(len(views)):
            fn(k)
        return 1000 * (time.perf_counter() - t0) / len(views)

    rounds: dict[str, list[float]] = {k: [] for k in ("act", "encoder", "waynet", "goal_head", "worker", "orb_match",
                                                      "bare_resnet18", "act_onnx", "act_onnx_int8", "onnx_networks")}
    for b in range(1, len(streams) + 1):
        for backend in BACKENDS:
            rounds[f"batch{b}_{backend}"] = []
    np_arrs = [a.numpy() for a in arrs]
    np_way, np_depth = [w.numpy() for w in way_in], [d.numpy() for d in depth]
    with torch.no_grad():
        goal_view = encode_views(m.encoder, arrs[0])
        cur_views = [encode_views(m.encoder, a) for a in arrs]
        for _ in range(args.rounds):
            rounds["act"].append(act_all(agent))
            rounds["encoder"].append(timed(lambda k: m.imitator(encode_views(m.encoder, arrs[k]).emb)))
            rounds["waynet"].append(timed(lambda k: m.waynet.logits(way_in[k])))
            if m.goal_net is not None:
                rounds["goal_head"].append(timed(lambda k: m.goal_net(cur_views[k], goal_view)))
            if m.worker is not None:
                rounds["worker"].append(timed(lambda k: m.worker(depth[k], torch.tensor([[0.5, 0.5]]))))
            rounds["orb_match"].append(timed(lambda k: orb.match_features(orb.features(views[k].rgb), goal_feats[0])))
            rounds["bare_resnet18"].append(timed(lambda k: bare(arrs[k][:, :3])))
            rounds["act_onnx"].append(act_all(onnx_agent))
            rounds["act_onnx_int8"].append(act_all(int8_agent))
            for b in range(1, len(streams) + 1):
                for backend in BACKENDS:
                    rounds[f"batch{b}_{backend}"].append(batched(backend, b))
            goal_np = [t.numpy() for t in goal_view.parts()]
            rounds["onnx_networks"].append(timed(lambda k: (
                feats := mo.view(np_arrs[k]), mo.waynet(np_way[k]),
                mo.goal(*feats[:4], *goal_np) if mo.goal is not None else None,
                mo.worker(np_depth[k], np.array([[0.5, 0.5]], np.float32)) if mo.worker is not None else None)))
    med = {k: statistics.median(v) for k, v in rounds.items() if v}
    nets = sum(med.get(k, 0.0) for k in ("encoder", "waynet", "goal_head", "worker"))
    figures = {"ms": med, "networks_ms": nets, "act_over_networks": med["act"] / nets,
               "act_onnx_over_act": med["act_onnx"] / med["act"],
               "act_onnx_int8_over_act": med["act_onnx_int8"] / med["act"],
               "act_onnx_over_onnx_networks": med["act_onnx"] / med["onnx_networks"],
               "act_over_bare_resnet18": med["act"] / med["bare_resnet18"], "rounds": rounds,
               "options": {**extra, "matcher": agent.options.matcher, "worker": agent.options.worker}}
    for k, v in med.items():
        print(f"{k:>14}: {v:6.2f} ms")
    print(f"networks at batch 1: {nets:.2f} ms; act / networks = {figures['act_over_networks']:.2f}; "
          f"act / bare ResNet-18 = {figures['act_over_bare_resnet18']:.2f}")
    print(f"backend onnx: act_onnx / act = {figures['act_onnx_over_act']:.2f}; act_onnx / its networks = "
          f"{figures['act_onnx_over_onnx_networks']:.2f}")
    print(f"backend onnx-int8: act_onnx_int8 / act = {figures['act_onnx_int8_over_act']:.2f}")
    path = record("agent_step", {"machine": machine_info(("torch", "onnxruntime")), "views": len(views), **figures})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
