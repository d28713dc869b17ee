"""Goal-recognition views where the agent went wrong: its own states, rendered again and labelled.

`feudalnav goal-views` draws views around goals by a fixed recipe. An agent that stops falsely does so at states
that recipe rarely draws (a look-alike corner 1.5 m from the goal, a wall), and one that passes its goal without
stopping was at poses the head scored low. This module takes the per-episode results of an evaluation
(`feudalnav eval ... --out DIR`: results.jsonl with trajectories and goal traces), picks per episode the states
that matter for the stop decision (the stop pose, the steps of highest confidence away from the goal, the steps
within the stop radius where confidence stayed low, a few other steps near the goal and anywhere along the path),
renders them with the episode's goal view, and writes them in the goal-views layout, labelled against every goal
of the house. The matcher trained on both (`feudalnav train-goal --views A --views B`) sees its own mistakes:
imitation of ground truth on the agent's state distribution, as DAgger does for actions.

Only houses of the train or val split are accepted (the test split is never trained on).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.episodes import Episode
from services.nav_types import Pose
from sim_worker.goal_views.around_goals import render_view_set
from sim_worker.house.schema import House
from sim_worker.world.navgrid import NavGrid
from sim_worker.world.render import DEFAULT_RESOLUTION

MINED_VIEWS_VERSION = 1
KINDS = ("goal", "stop", "confident", "missed", "close", "path")


@dataclass(frozen=True)
class MineConfig:
    confident: int = 6  # steps of highest confidence more than stop_radius_m from the goal
    missed: int = 4  # steps within stop_radius_m and 30 deg of the goal pose with confidence below alpha_m
    close: int = 3  # other steps within 2.5 m of the goal
    path: int = 3  # other steps anywhere along the path
    alpha_m: float = 0.5  # the stop threshold the run used: below it a step within the stop radius was "missed"
    stop_radius_m: float = 1.0
    stop_yaw_deg: float = 30.0
    min_gap_steps: int = 3  # chosen steps of one kind are at least this far apart in time
    seed: int = 0
    width: int = DEFAULT_RESOLUTION[0]
    height: int = DEFAULT_RESOLUTION[1]
    version: int = MINED_VIEWS_VERSION

    def __post_init__(self) -> None:
        for name in ("confident", "missed", "close", "path", "min_gap_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.alpha_m < 1.0:
            raise ValueError(f"alpha_m must be in (0, 1), got {self.alpha_m}")


@dataclass(frozen=True)
class MinedPose:
    pose: Pose
    kind: str  # one of KINDS
    episode: int  # index of the episode (goal) it was mined for, within its house


def _spread(candidates: Sequence[int], n: int, gap: int) -> list[int]:
    """Up to n of the candidates (in their order of preference), no two closer than ``gap`` steps."""
    out: list[int] = []
    for c in candidates:
        if len(out) >= n:
            break
        if all(abs(c - o) >= gap for o in out):
            out.append(c)
    return out


def mine_episode(result: dict[str, Any], goal: Pose, config: MineConfig, rng: np.random.Generator) -> list[tuple[Pose, str]]:
    """The poses worth rendering from one episode's result (trajectory rows x, y, yaw, action, collided)."""
    traj = result.get("trajectory")
    trace = result.get("goal_trace") or {}
    conf = trace.get("confidence") if isinstance(trace, dict) else None
    if not isinstance(traj, list) or len(traj) < 2:
        raise ValueError(f"result {result.get('episode_key')!r}: no trajectory (was it written by `feudalnav eval`?)")
    if not isinstance(conf, list):
        raise ValueError(f"result {result.get('episode_key')!r}: no goal trace (an agent without goal confidence?)")
    # step k's observation was taken at trajectory[k]; a stop repeats the last pose with action 0
    steps = min(len(conf), len(traj))
    xy = np.array([(r[0], r[1]) for r in traj[:steps]], dtype=np.float64)
    yaw = np.array([r[2] for r in traj[:steps]], dtype=np.float64)
    c = np.array([-1.0 if v is None else float(v) for v in conf[:steps]])
    d = np.hypot(xy[:, 0] - goal.x, xy[:, 1] - goal.y)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (goal.yaw - yaw)))))
    at_goal = (d <= config.stop_radius_m) & (dyaw <= config.stop_yaw_deg)
    chosen: list[tuple[int, str]] = []
    if result.get("metrics", {}).get("stopped"):
        chosen.append((steps - 1, "stop"))
    away = np.flatnonzero((d > config.stop_radius_m) & (c >= 0))
    order = away[np.argsort(-c[away], kind="stable")]
    chosen += [(k, "confident") for k in _spread(order.tolist(), config.confident, config.min_gap_steps)]
    missed = np.flatnonzero(at_goal & (c >= 0) & (c < config.alpha_m))
    order = missed[np.argsort(c[missed], kind="stable")]
    chosen += [(k, "missed") for k in _spread(order.tolist(), config.missed, config.min_gap_steps)]
    taken = {k for k, _ in chosen}
    close = [int(k) for k in rng.permutation(np.flatnonzero(d <= 2.5)) if int(k) not in taken]
    chosen += [(k, "close") for k in _spread(close, config.close, config.min_gap_steps)]
    taken = {k for k, _ in chosen}
    rest = [int(k) for k in rng.permutation(steps) if int(k) not in taken]
    chosen += [(k, "path") for k in _spread(rest, config.path, config.min_gap_steps)]
    return [(Pose(float(xy[k, 0]), float(xy[k, 1]), float(yaw[k])), kind) for k, kind in chosen]


def mine_house(results: Sequence[dict[str, Any]], episodes: Sequence[Episode], config: MineConfig) -> list[MinedPose]:
    """Per episode of one house: its goal pose, then the poses mined from its result."""
    out: list[MinedPose] = []
    for g, (r, ep) in enumerate(zip(results, episodes)):
        key = hashlib.sha256(f"{config.seed}:{ep.key}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(key[:8], "little"))
        out.append(MinedPose(ep.goal, "goal", g))
        out += [MinedPose(p, kind, g) for p, kind in mine_episode(r, ep.goal, config, rng)]
    return out


def make_mined_views(house: House, results: Sequence[dict[str, Any]], episodes: Sequence[Episode],
                     config: MineConfig, texture_dir: Path | None = None) -> dict[str, np.ndarray]:
    """The goal-views layout (sim_worker.goal_views.around_goals) for one house, plus each view's kind and episode key."""
    mined = mine_house(results, episodes, config)
    poses = [m.pose for m in mined]
    goal_index = [i for i, m in enumerate(mined) if m.kind == "goal"]
    out = render_view_set(house, NavGrid.from_house(house), poses, [m.episode for m in mined], goal_index,
                          config.width, config.height, texture_dir)
    out["kind"] = np.array([KINDS.index(m.kind) for m in mined], dtype=np.int8)
    out["episode_keys"] = np.array([e.key for e in episodes])
    return out


def fingerprint(config: MineConfig, results: Sequence[dict[str, Any]]) -> str:
    """Settings and a digest of the results the views were mined from: a rerun on other results is refused."""
    digest = hashlib.sha256(json.dumps(list(results), sort_keys=True).encode()).hexdigest()[:16]
    return json.dumps({**asdict(config), "results": digest}, sort_keys=True)


def write_mined_views(house: House, results: Sequence[dict[str, Any]], episodes: Sequence[Episode], out_dir: Path,
                      config: MineConfig, texture_dir: Path | None = None) -> Path:
    """``out_dir/<house>.npz`` (kept when already written from the same results and settings)."""
    path = out_dir / f"{house.name}.npz"
    fp = fingerprint(config, results)
    if path.is_file():
        try:
            with np.load(path) as z:
                if str(z["fingerprint"]) == fp:
                    return path
        except (OSError, ValueError, KeyError):
            pass
        raise FileExistsError(f"{path} was mined from other results or settings; remove it or choose another --out")
    data = make_mined_views(house, results, episodes, config, texture_dir)
    data["fingerprint"] = np.array(fp)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **data)
    tmp.replace(path)
    return path


def read_results(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """Per-episode results of `feudalnav eval` (results.jsonl files or the folders holding them), in order."""
    rows: list[dict[str, Any]] = []
    for p in paths:
        f = Path(p) / "results.jsonl" if Path(p).is_dir() else Path(p)
        if not f.is_file():
            raise FileNotFoundError(f"{p}: no results.jsonl (write one with `feudalnav eval ... --out DIR`)")
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{f}:{n}: not JSON ({err})") from None
            if not isinstance(row, dict) or not isinstance(row.get("episode_key"), str):
                raise ValueError(f"{f}:{n}: not a per-episode result (no episode_key)")
            rows.append(row)
    return rows


def group_by_house(results: Sequence[dict[str, Any]], episodes: Sequence[Episode],
                   house_names: Sequence[str]) -> dict[str, tuple[list[dict[str, Any]], list[Episode]]]:
    """The results matched to their episodes, by house; ValueError for an episode or house not in the split."""
    by_key = {e.key: e for e in episodes}
    allowed = set(house_names)
    out: dict[str, tuple[list[dict[str, Any]], list[Episode]]] = {}
    seen: set[str] = set()
    for r in results:
        key = r["episode_key"]
        if key in seen:
            continue  # the same episode in two result files: mined once
        seen.add(key)
        ep = by_key.get(key)
        if ep is None:
            raise ValueError(f"result for episode {key!r}: not an episode of this split (mine train or val runs only)")
        if ep.scene_id not in allowed:
            raise ValueError(f"episode {key!r}: house {ep.scene_id!r} is not a house of this split")
        rs, es = out.setdefault(ep.scene_id, ([], []))
        rs.append(r)
        es.append(ep)
    return out


def kind_counts(path: Path) -> dict[str, int]:
    with np.load(path) as z:
        kinds = z["kind"]
    return {k: int((kinds == i).sum()) for i, k in enumerate(KINDS)}


__all__ = ["KINDS", "MineConfig", "MinedPose", "group_by_house", "kind_counts", "make_mined_views", "mine_episode",
           "mine_house", "read_results", "write_mined_views"]
