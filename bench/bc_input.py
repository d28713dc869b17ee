"""How the BC baseline should see the goal: siamese encoder or concatenated channels, by held-out action accuracy.

Trains stage bc of `feudalnav train` (agent_worker/training/bc.py) twice on the same demonstrations, legs and epochs,
once per goal input (the full preset's BC sizes unless overridden), and records the held-out figures of each with
the machine in bench/results/bc_input.json (not a bench_*.py: run_all.py does not run it, it needs --demos). Make
demonstrations first, e.g.
`feudalnav demos --out DIR --preset tiny --trajectories 24 --max-frames 250 --total-frames 0`.

Run: python bench/bc_input.py --demos DIR [--work DIR] [--epochs 4] [--threads 1] [--inputs concat siamese]
With --work, a rerun resumes the runs there, and each run's weights are exported into DIR as bc_<input>/ (bc.pt +
bc.json: a checkpoint folder agent `bc` loads, e.g. `feudalnav eval --agent bc --option checkpoint=DIR/bc_concat`).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import machine_info, record  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, required=True)
    ap.add_argument("--work", type=Path, default=None, help="training folder (default: a temporary one)")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--inputs", nargs="+", default=None, help="goal inputs to train (default: both)")
    args = ap.parse_args()
    from agent_worker.nn.bcnet import BC_INPUTS
    from agent_worker.training.pipeline import PRESETS, Trainer

    preset = replace(PRESETS["full"], bc_epochs=args.epochs)
    work = args.work or Path(tempfile.mkdtemp(prefix="bc_input_"))
    trainer = Trainer(preset, args.demos, work, resume=True, progress=False, threads=args.threads)
    trainer.state.save(trainer.state_path)  # so that a rerun on the same --work resumes instead of starting over
    runs = {}
    for goal_input in args.inputs or BC_INPUTS:
        t0 = time.perf_counter()
        m = trainer.train_bc(goal_input)
        trainer.out = work / f"bc_{goal_input}"
        trainer.out.mkdir(exist_ok=True)
        trainer.export_bc(goal_input)
        runs[goal_input] = {"seconds": round(time.perf_counter() - t0, 1), **m}
        print(f"{goal_input}: held-out accuracy {m['accuracy']:.3f} (majority {m['majority_accuracy']:.3f}), stop "
              f"precision {m['stop_precision']:.3f} recall {m['stop_recall']:.3f}, per epoch {m['val_accuracy_per_epoch']}, "
              f"{runs[goal_input]['seconds']:.0f} s", flush=True)
    best = max(runs, key=lambda k: runs[k]["accuracy"])
    if set(runs) != set(BC_INPUTS):
        print(f"best of {sorted(runs)}: {best}; not recorded (only some of the inputs ran)")
        return 0
    path = record("bc_input", {"machine": machine_info(("torch",)), "demos": str(args.demos), "epochs": args.epochs,
                               "threads": args.threads, "image_size": list(preset.bc_image_size), "width": preset.bc_width,
                               "hidden": preset.bc_hidden, "best": best, "runs": runs})
    print(f"best: {best}; recorded {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
