"""Which of FeudalNav's rules takes its steps, and what its look-arounds see: where a path-length or stop lever should act.

Runs FeudalNav in process on val episodes (as bench_dev.py does) with each step tagged by the rule that chose its
action: the stop / closing in (feudalnav.close_in), a look-around (feudalnav.homing.LookAround), the escape
(feudalnav.unstuck), keeping clear (feudalnav.clearance), else the worker steering on the goal estimate ("homing")
or on WayNet's waypoint ("waynet"). The agent does not record this itself (its step stays lean): the bench wraps the
rule objects' methods for the length of each step. Printed and recorded per label:
- for the successful episodes, the forward moves and metres walked by each rule before and after the first step begun
  within 1 m of the goal ("after arrival": the walk a stop on arrival would save);
- for every complete look-around, its best P(stop) against the true distance from its spot to the goal (how well a
  look-around's best view tells a place at the goal from a look-alike: option look_rule_out).
Each label's entry replaces its own in bench/results/step_rules.json and keeps the others'.

    python bench/bench_step_rules.py --label NAME [--subset dev | --subset standard --per-cell 10:60]
        [--option KEY=VALUE ...] [--processes 2] [--data-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import RESULTS_DIR, machine_info  # noqa: E402

PEAK_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 1.01)
_WRAPPED = ((("close_in", "step"), "close_in"), (("look", "step"), "look"), (("unstuck", "override"), "escape"),
            (("clearance", "check"), "clearance"))


@contextmanager
def tagged_steps() -> Iterator[None]:
    """While open, FeudalNavAgent._rules appends {tags, p_stop, estimate_m} to agent._steps each step and
    episode_info() returns them as "steps"; the class is restored on exit. Nested, only the outer one wraps."""
    from agent_worker.feudalnav import agent as feudal

    cls = feudal.FeudalNavAgent
    if getattr(cls, "_steps_tagged", False):
        yield
        return
    rules, reset, info = cls._rules, cls.reset, cls.episode_info

    def tagged_rules(self: Any, obs: Any, wp: Any, head: Any) -> Any:
        tags: list[str] = []
        for (part, method), tag in _WRAPPED:
            obj = getattr(self, part)
            inner = getattr(obj, method)

            def wrapped(*a: Any, _inner: Any = inner, _tag: str = tag, **k: Any) -> Any:
                out = _inner(*a, **k)
                # clearance.check gets the worker's action first: it acted where it changed it
                if (out != a[0]) if _tag == "clearance" else (out is not None):
                    tags.append(_tag)
                return out
            setattr(obj, method, wrapped)
        try:
            out = rules(self, obs, wp, head)
        finally:
            for (part, method), _ in _WRAPPED:
                del getattr(self, part).__dict__[method]
        rel = self.home.relative()
        self._steps.append({"tags": tags, "p_stop": None if head is None else head[0], "estimate_m": rel and rel[0]})
        return out

    def tagged_reset(self: Any, goal: Any, *, seed: int) -> None:
        self._steps = []
        reset(self, goal, seed=seed)

    def tagged_info(self: Any) -> dict[str, Any]:
        return {**info(self), "steps": self._steps}

    cls._rules, cls.reset, cls.episode_info, cls._steps_tagged = tagged_rules, tagged_reset, tagged_info, True
    try:
        yield
    finally:
        cls._rules, cls.reset, cls.episode_info, cls._steps_tagged = rules, reset, info, False


def _tagged_shard(job: tuple[Any, ...]) -> list[dict[str, Any]]:
    """bench_feudalnav's shard with every step tagged (run_variant's shard, in its spawned process)."""
    from bench_feudalnav import _shard

    with tagged_steps():
        return _shard(job)


def step_rule(step: dict[str, Any]) -> str:
    tags = step["tags"]
    return tags[0] if tags else ("homing" if step["estimate_m"] is not None else "waynet")


def figures(results: list[dict[str, Any]], goals: dict[str, tuple[float, float]]) -> dict[str, Any]:
    """Forward moves / metres by rule before and after arrival (successes), and look-around peaks by distance."""
    moves = {"before": Counter(), "after": Counter()}
    metres = {"before": Counter(), "after": Counter()}
    looks = {f"{lo}-{hi}": Counter() for lo, hi in zip(PEAK_BINS, PEAK_BINS[1:])}
    successes = 0
    for r in results:
        gx, gy = goals[r["episode_key"]]
        tr, steps = r["trajectory"], r["agent_info"]["steps"]
        dist = [math.hypot(p[0] - gx, p[1] - gy) for p in tr]
        if r["metrics"]["success"] >= 1.0:
            successes += 1
            arrival = next(i for i, d in enumerate(dist) if d <= 1.0)
            for j, step in enumerate(steps):
                if tr[j + 1][3] == 1:  # services.nav_types.Action.MOVE_FORWARD
                    phase = "after" if j >= arrival else "before"
                    moves[phase][step_rule(step)] += 1
                    metres[phase][step_rule(step)] += math.hypot(tr[j + 1][0] - tr[j][0], tr[j + 1][1] - tr[j][1])
        j = 0
        while j < len(steps):
            if "look" not in steps[j]["tags"]:
                j += 1
                continue
            k = j
            while k < len(steps) and "look" in steps[k]["tags"]:
                k += 1
            peak = max((s["p_stop"] or 0.0) for s in steps[j:k + 1])  # the view after the last turn counts too
            band = "<=1m" if dist[j] <= 1.0 else ("1-2m" if dist[j] <= 2.0 else ">2m")
            looks[next(f"{lo}-{hi}" for lo, hi in zip(PEAK_BINS, PEAK_BINS[1:]) if lo <= peak < hi)][band] += 1
            j = k
    return {"episodes": len(results), "successes": successes,
            "forward_moves": {p: dict(c.most_common()) for p, c in moves.items()},
            "metres_per_success": {p: {k: round(v / max(successes, 1), 3) for k, v in c.most_common()}
                                   for p, c in metres.items()},
            "look_peaks": {b: dict(c) for b, c in looks.items()}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--label", required=True)
    p.add_argument("--subset", default="dev")
    p.add_argument("--per-cell", default=None, help="A:B: episodes A..B-1 of each cell (bench_dev.py's --per-cell)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--data-dir", type=Path, default=None)
    args = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from bench_dev import per_cell
    from bench_feudalnav import run_variant

    from services.cli import parse_key_values
    from services.settings import CommonSettings
    from sim_worker.episodes.splits import build_episodes, load_episodes

    try:
        options = parse_key_values(args.option, "--option")
    except ValueError as err:
        raise SystemExit(str(err)) from None
    settings = CommonSettings(data_dir=args.data_dir) if args.data_dir else CommonSettings()
    build_episodes("val", settings.houses_dir, settings.episodes_dir, subset=args.subset)
    episodes = per_cell(load_episodes("val", subset=args.subset, episodes_dir=settings.episodes_dir), args.per_cell)
    results, seconds = run_variant(episodes, options, settings.houses_dir, args.processes, shard=_tagged_shard)
    out = figures(results, {e.key: (e.goal.x, e.goal.y) for e in episodes})
    out.update(when=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), subset=args.subset, per_cell=args.per_cell,
               options=options, seconds=round(seconds, 1))
    print(json.dumps(out, indent=1))
    path = RESULTS_DIR / "step_rules.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    runs = {**old.get("runs", {}), args.label: out}
    path.write_text(json.dumps({"benchmark": "step_rules", "machine": machine_info(("torch", "pybullet")),
                                "runs": runs}, indent=1) + "\n")
    print(f"recorded {path} [{args.label}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
