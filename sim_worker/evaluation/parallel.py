"""The in-process evaluation spread over several processes (`feudalnav eval --processes N`).

The episodes, in the single-process order (by house, then as given), are cut into N contiguous runs of near-equal
length, so that each process builds few houses; each process runs `evaluate` on its share with its share of the
cores for torch (OMP_NUM_THREADS, set before any agent imports torch there) and sends every episode back as it
ends, for the progress bar. Every episode has its own seed (services.episodes.episode_seed) and a fresh agent, so
the runs are those of one process, episode by episode; they come back in the order of `episodes`.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from services.cli import usable_cores
from services.episodes import Episode
from services.signals import freeze_heap_for_exit
from sim_worker.evaluation.in_process import EvalConfig, evaluate
from sim_worker.evaluation.loop import EpisodeRun


def shares(n_episodes: int, processes: int) -> list[range]:
    """Contiguous ranges of the episode order, one per process (at most one per episode), lengths within one."""
    processes = max(1, min(processes, n_episodes))
    base, extra = divmod(n_episodes, processes)
    out, start = [], 0
    for p in range(processes):
        size = base + (1 if p < extra else 0)
        out.append(range(start, start + size))
        start += size
    return out


def set_torch_threads(threads: int) -> None:
    """Torch's CPU threads for this process, set before it is imported (the sim room never imports it)."""
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(max(1, threads))


def _child(indices: list[int], episodes: list[Episode], config: EvalConfig, threads: int, out: Any) -> None:
    set_torch_threads(threads)
    try:
        evaluate(episodes, config, on_episode=lambda i, run: out.put(("run", indices[i], run)))
    except BaseException:  # the parent raises it, with this process's traceback
        out.put(("error", -1, traceback.format_exc()))
    finally:
        out.put(("done", -1, None))
    freeze_heap_for_exit()


def evaluate_parallel(
    episodes: Sequence[Episode],
    config: EvalConfig,
    processes: int,
    progress: Callable[[int, int, EpisodeRun], None] | None = None,
    threads: int | None = None,
) -> list[EpisodeRun]:
    """`evaluate` over `processes` processes, each with `threads` torch threads (None: usable_cores() // processes,
    at least one); one process runs here, as `evaluate`."""
    order = sorted(range(len(episodes)), key=lambda i: (episodes[i].scene_id, i))
    parts = [[order[k] for k in r] for r in shares(len(episodes), processes)]
    if len(parts) <= 1:
        return evaluate(episodes, config, progress)
    threads = threads or max(1, usable_cores() // len(parts))
    ctx = multiprocessing.get_context("spawn")  # no forked copies of this process's threads
    out = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(part, [episodes[i] for i in part], config, threads, out), daemon=True)
             for part in parts]
    for p in procs:
        p.start()
    runs: dict[int, EpisodeRun] = {}
    done, errors = 0, []
    try:
        while done < len(procs):
            try:
                kind, index, value = out.get(timeout=5.0)
            except queue.Empty:
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"an evaluation process died (exit code {dead[0].exitcode})") from None
                continue
            if kind == "run":
                runs[index] = value
                if progress is not None:
                    progress(len(runs), len(episodes), value)
            elif kind == "error":
                errors.append(value)
            else:
                done += 1
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
    if errors:
        raise RuntimeError(f"an evaluation process failed:\n{errors[0]}")
    missing = [i for i in range(len(episodes)) if i not in runs]
    if missing:
        raise RuntimeError(f"{len(missing)} episodes came back from no process")
    return [runs[i] for i in range(len(episodes))]
