"""Int8 ranges for the onnx-int8 backend (agent_worker/nn/int8.py), and what the quantized networks cost.

--calibrate: FeudalNav (backend onnx, one thread) drives the train split's smoke subset (12 episodes: houses and
episodes are built when missing) in this process; every 4th call of each network listed in --nets keeps its inputs
(at most --samples per network), and the min and max of every float tensor of its fp32 graph over them are written to
the checkpoint's int8_ranges.json. Train houses only: val chooses, test reports.

Then, and alone with --time: each listed network fp32 against int8 at batch 1 and 3, one ONNX Runtime thread,
interleaved rounds (medians), on the recorded inputs. Records bench/results/int8.json (--out).

Run: python bench/bench_int8.py --calibrate [--checkpoint DIR] [--nets waynet_rgbd_mpm]   |   --time
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import machine_info, record  # noqa: E402

from services.settings import CommonSettings  # noqa: E402

CALIBRATION_SPLIT, CALIBRATION_SUBSET, EVERY = "train", "smoke", 4


def capture(nets: list[str], samples: int, checkpoint: str | None,
            settings: CommonSettings) -> tuple[dict[str, list[Any]], dict[str, Path]]:
    """Per network, the input lists of every EVERY-th call while FeudalNav drives the calibration episodes, and the
    fp32 graph it ran (the export cache's file)."""
    from agent_worker.nn import backends
    from sim_worker.episodes.splits import build_episodes, load_episodes
    from sim_worker.evaluation.in_process import EvalConfig, evaluate

    kept: dict[str, list[Any]] = defaultdict(list)
    graphs: dict[str, Path] = {}
    calls: Counter[str] = Counter()
    plain_init, plain_call = backends.OrtNet.__init__, backends.OrtNet.__call__

    def init(self: Any, path: Path, threads: int) -> None:
        plain_init(self, path, threads)
        self.stem = Path(path).stem
        graphs[self.stem] = Path(path)

    def call(self: Any, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        calls[self.stem] += 1
        if self.stem in nets and calls[self.stem] % EVERY == 1:
            for b in range(inputs[0].shape[0]):
                if len(kept[self.stem]) < samples:
                    kept[self.stem].append([np.array(x[b:b + 1], np.float32) for x in inputs])
        return plain_call(self, *inputs)

    build_episodes(CALIBRATION_SPLIT, settings.houses_dir, settings.episodes_dir, subset=CALIBRATION_SUBSET)
    episodes = load_episodes(CALIBRATION_SPLIT, subset=CALIBRATION_SUBSET, episodes_dir=settings.episodes_dir)
    options: dict[str, Any] = {"threads": 1, "backend": "onnx", **({"checkpoint": checkpoint} if checkpoint else {})}
    backends.OrtNet.__init__, backends.OrtNet.__call__ = init, call  # type: ignore[method-assign]
    try:
        results = list(evaluate(episodes, EvalConfig(agent="feudalnav", options=options, houses_dir=settings.houses_dir)))
    finally:
        backends.OrtNet.__init__, backends.OrtNet.__call__ = plain_init, plain_call  # type: ignore[method-assign]
    print(f"{len(results)} calibration episodes; inputs kept: {({n: len(kept[n]) for n in nets})}", flush=True)
    missing = [n for n in nets if not kept[n]]
    if missing:
        raise SystemExit(f"no calls of {missing} in the calibration episodes (known: {sorted(calls)})")
    return kept, graphs


def time_nets(kept: dict[str, list[Any]], graphs: dict[str, Path], ranges: dict[str, Any], rounds: int,
              work: Path) -> dict[str, Any]:
    from agent_worker.nn.backends import OrtNet
    from agent_worker.nn.int8 import quantize

    out: dict[str, Any] = {}
    for name, inputs in kept.items():
        if name not in ranges:
            raise SystemExit(f"the checkpoint has no int8 ranges for {name}: run with --calibrate")
        src = graphs[name]
        # quantized anew into this run's folder: a file beside src may be of other ranges (src's key predates them)
        q = quantize(src, ranges[name], work / f"{name}.int8.onnx")
        nets = {"fp32": OrtNet(src, 1), "int8": OrtNet(q, 1)}
        times: dict[str, list[float]] = defaultdict(list)
        for _ in range(rounds):
            for batch in (1, 3):
                feed = [np.concatenate([s[i] for s in inputs[:batch]]) for i in range(len(inputs[0]))]
                for kind, net in nets.items():
                    for _ in range(3):
                        net(*feed)
                    t0 = time.perf_counter()
                    for _ in range(50):
                        net(*feed)
                    times[f"{kind}_batch{batch}"].append((time.perf_counter() - t0) * 1000 / 50)
        med = {k: statistics.median(v) for k, v in times.items()}
        errs = [float(np.max(np.abs(nets["int8"](*s)[0] - nets["fp32"](*s)[0]))) for s in inputs[:50]]
        out[name] = {"ms": med, "rounds": dict(times), "int8_over_fp32_batch1": med["int8_batch1"] / med["fp32_batch1"],
                     "int8_over_fp32_batch3": med["int8_batch3"] / med["fp32_batch3"],
                     "max_abs_output_difference_median": statistics.median(errs)}
        print(f"{name}: fp32 {med['fp32_batch1']:.2f} / int8 {med['int8_batch1']:.2f} ms at batch 1 "
              f"({out[name]['int8_over_fp32_batch1']:.2f}x), {med['fp32_batch3']:.2f} / {med['int8_batch3']:.2f} ms at "
              f"batch 3; output difference (median of max |d|) {out[name]['max_abs_output_difference_median']:.4f}",
              flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibrate", action="store_true", help="measure the ranges and write the checkpoint's file")
    ap.add_argument("--time", action="store_true", help="only time fp32 against int8 (on inputs captured anew)")
    ap.add_argument("--checkpoint", default=None, help="weights folder (default: the committed agent_worker/weights)")
    ap.add_argument("--nets", nargs="+", default=["waynet_rgbd_mpm"], help="networks to quantize (export names)")
    ap.add_argument("--samples", type=int, default=400, help="inputs kept per network")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default="int8", help="bench/results/<out>.json")
    args = ap.parse_args()
    if not (args.calibrate or args.time):
        ap.error("say --calibrate or --time")
    if args.samples < 1 or args.rounds < 1:
        ap.error("--samples and --rounds must be >= 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from agent_worker.nn.checkpoints import folder_of
    from agent_worker.nn.int8 import measure_ranges, read_ranges, write_ranges

    torch.set_num_threads(1)
    settings = CommonSettings()
    folder = folder_of(args.checkpoint)
    kept, graphs = capture(args.nets, args.samples, args.checkpoint, settings)
    if args.calibrate:
        measured = {n: measure_ranges(graphs[n], kept[n]) for n in args.nets}
        about = {"measured_on": f"{CALIBRATION_SPLIT}/{CALIBRATION_SUBSET}, every {EVERY}th call, "
                                f"{ {n: len(kept[n]) for n in args.nets} } inputs", "by": "bench/bench_int8.py --calibrate"}
        path = write_ranges(folder, {**read_ranges(folder), **measured}, about)
        print(f"wrote {path}")
    # the graphs timed are those the capture ran (the ranges file has since changed the weights' digest, so the
    # agents' exports get a new key: the same graph, exported again)
    with tempfile.TemporaryDirectory(prefix="bench-int8-") as work:
        figures = time_nets(kept, graphs, read_ranges(folder), args.rounds, Path(work))
    path = record(args.out, {"networks": figures, "checkpoint": str(folder),
                           "machine": machine_info(("torch", "onnxruntime"))})
    print(f"recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
