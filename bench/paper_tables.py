"""The paper's three tables in this world, through a running service, one job per row.

- Table 1: oracle, random, BC (`bc`), FeudalNav on the test subset (`--subset`, default `standard`: 600 episodes).
- Table 2: every ablation row of the paper (MPM or not; WayNet RGB / RGBD / 3 RGBD; Det or classifier worker), plus
  RGB WayNet with the classifier and the paper's keypoint matcher (`matcher=orb`), each with its options, on a fixed
  cut of the subset: the first `--cut-per-cell` episodes (default 50) of each of its 6 cells, in the order the
  service and `feudalnav eval` read them (50 per cell: 300 of `standard`, all rows on the same episodes, so that
  each row's difference to FeudalNav is a paired comparison). The script writes the cut as a subset
  of its own, `<data-dir>/episodes/<split>/subsets/<subset>_cut<N>/` (cell files, byte-reproducible; the api reads
  subsets from its data folder: with `--api` elsewhere, point `--data-dir` at that folder, or copy the folder
  there). `--cut-per-cell 0`: the whole subset.
- Table 3: the paper's protocol: FeudalNav's failures in Table 1 rerun with the simulated partner
  (`failures_of=<its job>`, `hf_mode=simulated`): success and SPL per difficulty without and with feedback (the
  reruns replace the failures), and interventions per rerun episode by difficulty.
Beside each row: reach (the path came within 1 m), stop precision, mean steps, collisions, and the paper's Gibson
averages. Paired comparisons (bench/paper_paired.py), each with a 95 % interval from a paired bootstrap over
episodes: every Table 2 row against FeudalNav's defaults on the same episodes, the paper's findings claim by claim
(holds / reversed / cannot tell), and Table 3's lift. Writes `<out>/paper_tables.md` and `.json` (default
bench/results/): date, machine, the service's workers, checkpoint digests, job ids, each row's wall time and its
per-episode outcomes (so the intervals can be made again from the JSON alone).

All rows are submitted at once with priorities in RUN_ORDER: the service runs a row's episodes together (they
batch on the agent workers), the next row fills the slots of one that is ending, and each row is recorded, and the
tables rewritten, as soon as its job ends: a run cut short keeps every row that finished.

Resumable: the JSON is rewritten after every submission; a rerun reuses each row's job when the service still has
it with the same options and the checkpoint's digest is unchanged, waiting for it when it is still running, and
submits again only rows whose job failed, was cancelled, is gone or was made otherwise. `--adopt ROW=JOB` takes a done
job the service already holds as a row (another bench's, e.g. bench_test_standard.py's test job as Table 1's FeudalNav
row), after checking that it has the row's agent, options, episodes and weights. A row whose job failed is
reported as failed; a row the local checkpoint cannot build (no bc.pt; a WayNet variant it lacks) is reported as
not run, with the reason, and not submitted. A run with `--rows` keeps the other rows' records: the tables show every
row the JSON holds, each with the run of the script that made it (`runs`: command, machine, workers, checkpoints),
and a kept row made on other episodes than this run's (another subset or cut) is flagged, its numbers not shown.

Checked end to end on test/smoke with `feudalnav up` (2 cores): oracle, random, FeudalNav, one Table 2 row on a
1-per-cell cut and Table 3 (8 failures rerun, 2 recovered) in about 5 minutes; a second run reused all five jobs,
and new jobs of the random and FeudalNav rows gave the same cells. tests/test_paper_tables.py runs it against a
service with the random and oracle agents.

Run: feudalnav up (or any deployment), then
  python bench/paper_tables.py [--api URL] [--data-dir DIR] [--subset standard] [--cut-per-cell 50]
      [--rows ID ...] [--adopt ROW=JOB ...] [--checkpoint DIR] [--bc-checkpoint DIR] [--out DIR] [--timeout S]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchlib import RESULTS_DIR, machine_info  # noqa: E402
from paper_paired import claim_lines, difference_lines, lift, per_episode  # noqa: E402

from agent_worker.nn.checkpoints import BC_FILES, WEIGHTS_DIR, bc_files, digest_of, feudalnav_files  # noqa: E402
from services.metrics import CURVATURES, DIFFICULTIES  # noqa: E402
from services.states import JOB_TERMINAL  # noqa: E402

DEFAULT_WEIGHTS = WEIGHTS_DIR


@dataclass(frozen=True)
class Row:
    id: str
    table: int
    name: str
    agent: str
    variant: dict[str, Any] = field(default_factory=dict)
    paper: dict[str, tuple[float, float]] | None = None  # curvature -> the paper's average (success, SPL), Gibson
    hf_mode: str = "none"
    failures_of: str | None = None  # the id of the row whose failures this row reruns


def _fn(name: str, paper: tuple[tuple[float, float], tuple[float, float]] | None, **variant: Any) -> Row:
    return Row(f"t2_{name}", 2, name, "feudalnav", variant,
               None if paper is None else {"straight": paper[0], "curved": paper[1]})


ROWS: tuple[Row, ...] = (
    Row("t1_oracle", 1, "Oracle (shortest-path follower, privileged)", "oracle"),
    Row("t1_random", 1, "Random", "random"),
    Row("t1_bc", 1, "BC w/ ResNet + GRU", "bc", paper={"straight": (19.5, 18.8), "curved": (1.7, 1.4)}),
    Row("t1_feudalnav", 1, "FeudalNav", "feudalnav", paper={"straight": (67.5, 55.5), "curved": (60.2, 39.1)}),
    # Table 2, the paper's rows in its order: MPM (-/+), WayNet input, low-level worker; averages from its Table 2
    _fn("nompm_rgb_det", ((36.52, 21.75), (28.50, 10.49)), mpm=False, waynet_input="rgb", worker="det"),
    _fn("nompm_rgbd_det", ((37.51, 22.06), (28.30, 10.37)), mpm=False, worker="det"),
    _fn("nompm_3rgbd_det", ((36.51, 20.53), (29.33, 9.77)), mpm=False, waynet_input="3rgbd", worker="det"),
    _fn("mpm_rgbd_det", ((57.91, 49.84), (41.20, 23.31)), worker="det"),
    _fn("mpm_3rgbd_det", ((61.43, 43.74), (52.47, 23.14)), waynet_input="3rgbd", worker="det"),
    _fn("mpm_rgbd_cl", ((67.54, 55.52), (60.20, 39.11))),  # the official configuration
    _fn("mpm_3rgbd_cl", ((39.96, 39.22), (25.33, 23.85)), waynet_input="3rgbd"),
    _fn("mpm_rgb_cl", None, waynet_input="rgb"),  # not in the paper's table
    _fn("matcher_orb", None, matcher="orb"),  # the paper's keypoint matcher (ORB here for SuperGlue)
    Row("t3_feedback", 3, "FeudalNav + simulated partner, on its Table 1 failures", "feudalnav", hf_mode="simulated",
        failures_of="t1_feudalnav"),
)
# the order the rows run in (their jobs' priorities): FeudalNav and its Table 2 twin first (every paired comparison
# and Table 3 need them), then the rows the paper's claims compare, the baselines, the rest; the slowest (ORB) last
RUN_ORDER = ("t1_feudalnav", "t2_mpm_rgbd_cl", "t3_feedback", "t2_mpm_rgbd_det", "t2_nompm_rgbd_det", "t1_bc",
             "t1_oracle", "t1_random", "t2_mpm_3rgbd_det", "t2_nompm_3rgbd_det", "t2_mpm_3rgbd_cl", "t2_nompm_rgb_det",
             "t2_mpm_rgb_cl", "t2_matcher_orb")
PAPER_T3 = {"without": (67.87, 49.51), "with": (80.78, 56.19),
            "interventions": {"easy": 6.11, "medium": 4.33, "hard": 3.91}}


# ---- checkpoints ---------------------------------------------------------------------------------------------
def checkpoint_files(agent: str, folder: Path) -> list[Path]:
    """What an agent loads from a checkpoint folder: bc's two files; FeudalNav's weights and configs."""
    return bc_files(folder) if agent == "bc" else feudalnav_files(folder)


def digest(agent: str, folder: Path) -> str | None:
    """sha256 (16 hex) over the names and bytes of what `agent` loads (what its agent workers announce for it);
    None when something is missing here."""
    return digest_of(checkpoint_files(agent, folder))


def file_digests(agent: str, folder: Path) -> dict[str, str]:
    """sha256 (16 hex) of each file `agent` loads that is there: what a later run compares to say what changed."""
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest()[:16] for f in checkpoint_files(agent, folder) if f.is_file()}


def checkpoint_changes(before: dict[str, str], after: dict[str, str]) -> str:
    """The files added, changed and removed between two runs' checkpoints, in words ('' when none)."""
    parts = [(word, sorted(names)) for word, names in (
        ("added", set(after) - set(before)), ("changed", {n for n in set(after) & set(before) if after[n] != before[n]}),
        ("removed", set(before) - set(after))) if names]
    return "; ".join(f"{word} {', '.join(names)}" for word, names in parts)


def unavailable(row: Row, folder: Path) -> str | None:
    """Why the local checkpoint cannot build the row's agent, or None (also when the folder is not readable here)."""
    if not folder.is_dir():
        return None
    if row.agent == "bc" and not all((folder / f).is_file() for f in BC_FILES):
        return f"no BC weights (bc.pt, bc.json) in {folder}: train them with `feudalnav train` (stage bc)"
    if row.agent == "feudalnav" and (folder / "manifest.json").is_file():
        v = row.variant
        name = f"{v.get('waynet_input', 'rgbd')}_{'mpm' if v.get('mpm', True) else 'nompm'}"
        held = json.loads((folder / "manifest.json").read_text()).get("waynet_variants", [])
        if name not in held:
            return f"the checkpoint has no WayNet variant {name!r} (it holds {held})"
    return None


# ---- the cut --------------------------------------------------------------------------------------------------
def write_cut(data_dir: Path, split: str, subset: str, per_cell: int) -> tuple[str, int]:
    """The first per_cell episodes of each cell of the subset, written as a subset of its own (cell files in
    <split>/subsets/<subset>_cut<N>/, which the api serves as subset <subset>_cut<N>); (its name, episodes).
    The subset is read as the api reads it (api.episode_selection), built first when its files are missing."""
    from api.episode_selection import EpisodeSelection, SelectionError, select_episodes
    from services.settings import CommonSettings

    settings = CommonSettings(data_dir=data_dir)
    try:
        episodes = select_episodes(settings.episodes_dir, EpisodeSelection(split, subset))
    except SelectionError:  # not built yet: as `feudalnav episodes --split S --subset X` would
        from sim_worker.episodes.splits import build_episodes

        build_episodes(split, settings.houses_dir, settings.episodes_dir, subset=subset)
        episodes = select_episodes(settings.episodes_dir, EpisodeSelection(split, subset))
    if per_cell <= 0:
        return subset, len(episodes)
    from services.episodes import episode_file_name, per_cell_range, write_episode_file

    cells: dict[tuple[str, str], list[Any]] = defaultdict(list)
    for e in per_cell_range(episodes, 0, per_cell):
        cells[(e.curvature, e.difficulty)].append(e)
    name = f"{subset}_cut{per_cell}"
    folder = settings.episodes_dir / split / "subsets" / name
    for old in folder.glob("*.json.gz"):
        old.unlink()
    for (curvature, difficulty), eps in cells.items():  # byte-reproducible files: the same cut, the same bytes
        write_episode_file(folder / episode_file_name(curvature, difficulty), eps)
    return name, sum(len(v) for v in cells.values())


# ---- the service ----------------------------------------------------------------------------------------------
class Api:
    def __init__(self, base: str, token: str) -> None:
        import httpx

        self.http = httpx.Client(base_url=base.rstrip("/"), timeout=60.0, headers={"Authorization": f"Bearer {token}"})
        self.base = base

    def get(self, path: str, **params: Any) -> Any:
        r = self.http.get(path, params=params or None)
        if r.status_code == 404:
            return None
        r.raise_for_status()
        return r.json()

    def submit(self, body: dict[str, Any]) -> dict[str, Any]:
        r = self.http.post("/jobs", json=body)
        if r.status_code >= 400:
            raise RuntimeError(f"the api refused {body}: {r.status_code} {r.text}")
        return r.json()

    def episodes(self, job_id: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        offset: int | None = 0
        while offset is not None:
            page = self.get(f"/jobs/{job_id}/episodes", limit=1000, offset=offset)
            out += page["items"]
            offset = page["next_offset"]
        return out


def job_matches(job: dict[str, Any], body: dict[str, Any], defaults: dict[str, Any] | None = None) -> bool:
    """Whether a job the service holds was made with the body's agent, options and episodes: exactly its options,
    or, given the agent's option defaults, options that resolve over them to the same values (a job that named as
    options what are the defaults now: e.g. a bench's --variant run before the default changed)."""
    filters = job.get("filters") or {}
    if defaults is None:
        same_options = job["variant"] == body["variant"]
    else:
        same_options = {**defaults, **job["variant"]} == {**defaults, **body["variant"]}
    return (job["agent"] == body["agent"] and same_options and job["split"] == body["split"]
            and job["subset"] == body["subset"] and job["hf_mode"] == body["hf_mode"] and job["seed"] == body["seed"]
            and job["checkpoint"] == body.get("checkpoint") and filters.get("failures_of") == body.get("failures_of"))


@dataclass
class Plan:
    """What the run needs to know besides the rows: where, which episodes, which weights."""

    split: str
    subset: str
    cut: str
    checkpoints: dict[str, str | None]  # agent -> checkpoint path given to the service (None: the workers' default)
    local: dict[str, Path]  # agent -> the folder read here for the digest and the availability check
    digests: dict[str, str | None] = field(default_factory=dict)

    def body(self, row: Row, job_ids: dict[str, int]) -> dict[str, Any]:
        body: dict[str, Any] = {"agent": row.agent, "variant": dict(row.variant), "split": self.split,
                                "subset": self.cut if row.table == 2 else self.subset, "hf_mode": row.hf_mode, "seed": 0}
        if self.checkpoints.get(row.agent):
            body["checkpoint"] = self.checkpoints[row.agent]
        if row.failures_of is not None:
            body["failures_of"] = job_ids[row.failures_of]
        return body


# ---- running the rows -----------------------------------------------------------------------------------------
RUN_KEYS = ("command", "api", "machine", "workers", "checkpoints")  # what each run of the script records of itself


class Ledger:
    """<out>/paper_tables.json: each row's job, spec and outcome, and which run of the script made it (`runs`, the
    row's `run`: a run with --rows keeps the other rows' records); rewritten after every change (resumption)."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        old = json.loads(path.read_text()) if path.is_file() else {}
        self.rows: dict[str, dict[str, Any]] = old.get("rows", {})
        self.runs: list[dict[str, Any]] = old.get("runs", [])
        if not self.runs and "command" in old:  # a ledger from before `runs`: its header was its only run
            self.runs = [{k: old.get(k) for k in (*RUN_KEYS, "finished")}]
            for rec in self.rows.values():
                rec.setdefault("run", 0)
        self.header = header
        self.runs.append({**{k: header.get(k) for k in RUN_KEYS}, "started": _now()})
        self.run = len(self.runs) - 1
        self.extra: dict[str, Any] = {k: old[k] for k in ("table3", "same_episodes") if k in old}

    def mark_other_episodes(self, plan: Plan) -> None:
        """Flag the kept rows that an earlier run made on other episodes than this run's (their numbers are not
        shown beside this run's; a run with the row replaces the record)."""
        for rid, rec in self.rows.items():
            body = rec.get("body")
            expected = plan.cut if rid.startswith("t2_") else plan.subset
            rec.pop("other_episodes", None)
            if body and (body["split"], body["subset"]) != (plan.split, expected):
                rec["other_episodes"] = f"{body['split']}/{body['subset']}"

    def save(self) -> None:
        body = {"benchmark": "paper_tables", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                **self.header, **self.extra, "runs": self.runs, "rows": self.rows}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(body, indent=1, default=float) + "\n")
        tmp.replace(self.path)


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def agent_defaults(agent: str) -> dict[str, Any]:
    """The agent's options and their defaults, as this checkout's registry declares them."""
    from services.agent_registry import agent_spec

    return {o.name: o.default for o in agent_spec(agent).options}


def row_spec(plan: Plan, row: Row, body: dict[str, Any]) -> dict[str, Any]:
    """What a recorded job must match to stand for the row: its body, the checkpoint's digest and the agent's option
    defaults (a job's variant names only what differs from them: a job made under other defaults, an option whose
    default changed since or one added since, is not this row's)."""
    return {"body": body, "digest": plan.digests.get(row.agent), "defaults": agent_defaults(row.agent)}


def start_row(api: Api, ledger: Ledger, plan: Plan, row: Row, job_ids: dict[str, int]) -> int | None:
    """The row's job: the recorded one when the service still has it as specified and it did not fail, else a new
    one; None (recorded as not run) when the local checkpoint cannot build it or its source row has no job."""
    if row.failures_of is not None and row.failures_of not in job_ids:
        ledger.rows[row.id] = {"name": row.name, "table": row.table, "not_run": f"needs row {row.failures_of}'s job",
                               "run": ledger.run}
        return None
    folder = plan.local.get(row.agent)
    reason = unavailable(row, folder) if folder is not None else None
    body = plan.body(row, job_ids)
    spec = row_spec(plan, row, body)
    rec = {"name": row.name, "table": row.table, "options": row.variant, **spec, "run": ledger.run}
    if reason is not None:
        ledger.rows[row.id] = {**rec, "not_run": reason}
        ledger.save()
        return None
    prev = ledger.rows.get(row.id, {})
    if prev.get("job_id") and all(prev.get(k) == v for k, v in spec.items()):
        job = api.get(f"/jobs/{prev['job_id']}")
        if job is not None and job_matches(job, body, spec["defaults"]) and job["state"] not in ("failed", "cancelled"):
            print(f"[{row.id}] reusing job {job['id']} ({job['state']})", flush=True)
            ledger.rows[row.id] = {**prev, "reused": True, "run": ledger.run}
            return int(job["id"])
    job = api.submit({**body, "priority": -RUN_ORDER.index(row.id)})  # 0 first: a job of before ran at 0
    print(f"[{row.id}] submitted job {job['id']}: {job['total']} episodes, {body}", flush=True)
    ledger.rows[row.id] = {**rec, "job_id": job["id"], "reused": False, "submitted": time.time()}
    ledger.save()
    return int(job["id"])


def adopt_rows(api: Api, ledger: Ledger, plan: Plan, adopt: dict[str, int]) -> None:
    """Record finished jobs the service already holds (another bench's, an earlier run's) as rows: each must have
    the row's body (agent, options, episodes; for Table 3 the failures of Table 1's row as adopted or recorded) and
    the local checkpoint's digest, and be done. A ValueError names what does not match; nothing is recorded then."""
    by_id = {r.id: r for r in ROWS}
    recs: dict[str, dict[str, Any]] = {}
    job_ids = {rid: int(rec["job_id"]) for rid, rec in ledger.rows.items() if rec.get("job_id")}
    for rid in sorted(adopt, key=RUN_ORDER.index):  # Table 1's row before Table 3's, which reruns its failures
        row, job_id = by_id[rid], adopt[rid]
        if row.failures_of is not None and row.failures_of not in job_ids:
            raise ValueError(f"--adopt {rid}={job_id}: the row reruns the failures of row {row.failures_of}, which "
                             "has no job: adopt that row's too")
        job_ids[rid] = job_id
        body = plan.body(row, job_ids)
        job = api.get(f"/jobs/{job_id}")
        if job is None:
            raise ValueError(f"--adopt {rid}={job_id}: the service has no job {job_id}")
        spec = row_spec(plan, row, body)
        if not job_matches(job, body, spec["defaults"]):
            raise ValueError(f"--adopt {rid}={job_id}: job {job_id} is not this row's (its agent, options, episodes: "
                             f"{job['agent']} {job['variant']} {job['subset']} {job['hf_mode']}; the row's: {body})")
        if job.get("checkpoint_digest") != spec["digest"]:
            raise ValueError(f"--adopt {rid}={job_id}: job {job_id} ran weights {job.get('checkpoint_digest')}, "
                             f"the local checkpoint is {spec['digest']}")
        if job["state"] != "done":
            raise ValueError(f"--adopt {rid}={job_id}: job {job_id} is {job['state']}, not done")
        recs[rid] = {"name": row.name, "table": row.table, "options": row.variant, **spec, "run": ledger.run,
                     "job_id": job_id, "reused": True, "adopted": True}
        if job["variant"] != body["variant"]:  # named as options what are the defaults now (a bench's --variant)
            recs[rid]["job_variant"] = job["variant"]
    ledger.rows.update(recs)
    ledger.save()


def collect_row(api: Api, ledger: Ledger, row: Row, job: dict[str, Any]) -> None:
    """The row's outcome from its job: state, counts, the Table 1 cells; the first failure's error."""
    rec = ledger.rows[row.id]
    rec.pop("error", None)
    results = api.get(f"/jobs/{job['id']}/results")
    rec.update(state=job["state"], total=job["total"], counts=job["counts"], episodes=results["episodes"],
               table_cells=results["table"], goal_auc=results.get("goal_auc"))
    rec.pop("per_episode", None)
    rec["wall_s"] = _span_s(job.get("started_at"), job.get("finished_at"))
    if job["state"] == "done":
        rec["per_episode"] = per_episode(api.episodes(job["id"]))
    if job["state"] == "failed":
        failed = [e for e in api.episodes(job["id"]) if e["state"] == "failed"]
        rec["error"] = failed[0]["last_error"] if failed else "job failed"
    elif job["state"] not in JOB_TERMINAL:
        rec["error"] = f"still {job['state']} when the script stopped waiting"


def _span_s(start: str | None, end: str | None) -> float | None:
    """Seconds from a job's started_at to its finished_at (ISO 8601 as the api gives them), None while either is."""
    if not start or not end:
        return None
    return (datetime.fromisoformat(end.replace("Z", "+00:00")) - datetime.fromisoformat(start.replace("Z", "+00:00"))).total_seconds()


def run_rows(api: Api, ledger: Ledger, plan: Plan, rows: list[Row], timeout: float, poll: float = 2.0,
             on_row: Callable[[dict[str, int]], object] | None = None) -> dict[str, int]:
    """Every row's job submitted at once, with priorities in RUN_ORDER (the service runs a higher priority first,
    so each row's episodes are in flight together and batch on the agent workers, and the next row fills the slots
    of one that is ending); a row that reruns another's failures once that row is done. Each row is recorded, and
    `on_row(job_ids)` called, as soon as its job ends; at the timeout the rows still running are recorded so."""
    job_ids: dict[str, int] = {}  # rows whose job ended (done, failed or cancelled)
    pending: dict[str, int] = {}
    by_id = {r.id: r for r in rows}
    waiting = sorted((r for r in rows if r.failures_of is not None), key=lambda r: RUN_ORDER.index(r.id))
    for row in sorted((r for r in rows if r.failures_of is None), key=lambda r: RUN_ORDER.index(r.id)):
        if (j := start_row(api, ledger, plan, row, job_ids)) is not None:
            pending[row.id] = j
    ledger.save()
    deadline = time.monotonic() + timeout
    shown = ""
    while True:
        for row in list(waiting):  # its source row ended, or will never run here
            if row.failures_of in job_ids or row.failures_of not in pending:
                waiting.remove(row)
                if (j := start_row(api, ledger, plan, row, job_ids)) is not None:
                    pending[row.id] = j
        if not pending:
            return job_ids
        status = {j: api.get(f"/jobs/{j}") for j in set(pending.values())}
        line = ", ".join(f"{rid} (job {j}): {status[j]['state']} {100 * status[j]['progress']:.0f}%"
                         for rid, j in pending.items())
        if line != shown:
            print(f"  {line}", flush=True)
            shown = line
        ended = [rid for rid, j in pending.items() if status[j]["state"] in JOB_TERMINAL]
        for rid in ended:
            collect_row(api, ledger, by_id[rid], status[pending[rid]])
            job_ids[rid] = pending.pop(rid)
        if ended:
            ledger.save()
            if on_row is not None:
                on_row(job_ids)
        if time.monotonic() > deadline:
            for rid, j in pending.items():
                collect_row(api, ledger, by_id[rid], status[j])
            ledger.save()
            return job_ids
        time.sleep(poll)


def table3(api: Api, base_job: int, hf_job: int) -> dict[str, Any]:
    """Per difficulty (both curvatures), success and SPL without and with feedback, interventions per rerun."""
    base = {e["episode_key"]: e for e in api.episodes(base_job) if e["success"] is not None}
    reruns = {e["episode_key"]: e for e in api.episodes(hf_job) if e["success"] is not None}
    details = {k: api.get(f"/episodes/{e['id']}") for k, e in reruns.items()}
    counts = {k: len(d["interventions"]) for k, d in details.items()}
    # what went wrong without the partner, and whether the partner fixed it
    kinds = {k: failure_kind(api.get(f"/episodes/{base[k]['id']}")["metrics"]) for k in reruns if k in base}
    out: dict[str, Any] = {"base_job": base_job, "feedback_job": hf_job, "rerun_episodes": len(reruns),
                           "recovered": sum(int(e["success"] >= 1.0) for e in reruns.values()), "cells": {},
                           "failures": failures_by_kind(kinds, {k: e["success"] >= 1.0 for k, e in reruns.items()})}
    for d in DIFFICULTIES:
        keys = [k for k, e in base.items() if e["difficulty"] == d]
        merged = [reruns.get(k, base[k]) for k in keys]
        again = [counts[k] for k in keys if k in reruns]
        out["cells"][d] = {
            "episodes": len(keys), "reruns": len(again),
            "without": [_pct(base[k]["success"] for k in keys), _pct(base[k]["spl"] for k in keys)],
            "with": [_pct(e["success"] for e in merged), _pct(e["spl"] for e in merged)],
            "interventions_per_trial": sum(again) / len(again) if again else None}
    cells = [out["cells"][d] for d in DIFFICULTIES if out["cells"][d]["episodes"]]
    out["lift"] = lift(per_episode(list(base.values())), per_episode(list(reruns.values())))
    out["average"] = {k: [sum(c[k][i] for c in cells) / len(cells) for i in (0, 1)] if cells else None
                      for k in ("without", "with")}
    return out


FAILURE_KINDS = {"false_stop": "stopped more than 1 m from the goal",
                 "passed": "came within 1 m of the goal but never stopped",
                 "never_near": "never came within 1 m and never stopped"}


def failures_by_kind(kinds: dict[str, str | None], recovered: dict[str, bool]) -> dict[str, dict[str, int]]:
    """For each FAILURE_KINDS kind, the failures of that kind (episode key -> kind; None: not a failure) and how
    many of them `recovered` says were recovered."""
    out = {kind: {"episodes": 0, "recovered": 0} for kind in FAILURE_KINDS}
    for key, kind in kinds.items():
        if kind is not None:
            out[kind]["episodes"] += 1
            out[kind]["recovered"] += int(recovered.get(key, False))
    return out


def failure_kind(metrics: dict[str, Any]) -> str | None:
    """How an episode failed (None: it succeeded), from its stored metrics."""
    if metrics["success"] >= 1.0:
        return None
    if metrics["stopped"]:
        return "false_stop"
    return "passed" if metrics["reach"] >= 1.0 else "never_near"


def same_episodes(api: Api, ledger: Ledger) -> dict[str, Any] | None:
    """FeudalNav's Table 2 row (its defaults, on the cut) against its Table 1 job on the same episodes: how many
    episodes have the same success and SPL (seed 0: all of them), when the service holds both jobs."""
    recs = [ledger.rows.get(r, {}) for r in ("t1_feudalnav", "t2_mpm_rgbd_cl")]
    if not all(rec.get("state") == "done" for rec in recs):
        return None
    jobs = [api.get(f"/jobs/{rec['job_id']}") for rec in recs]
    if not all(j is not None and job_matches(j, rec["body"], rec.get("defaults")) for j, rec in zip(jobs, recs)):
        return None
    full, cut = ({e["episode_key"]: e for e in api.episodes(rec["job_id"])} for rec in recs)
    keys = [k for k in cut if k in full]
    same = sum(all(cut[k][f] == full[k][f] for f in ("success", "spl")) for k in keys)
    return {"table1_job": recs[0]["job_id"], "table2_job": recs[1]["job_id"], "episodes": len(keys), "identical": same}


def _pct(values: Any) -> float:
    v = [float(x) for x in values]
    return 100.0 * sum(v) / len(v) if v else float("nan")


# ---- the tables -----------------------------------------------------------------------------------------------
def _f(v: Any, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and v != v) else f"{v:.{digits}f}"


def _options(row: Row) -> str:
    return ", ".join(f"{k}={v}" for k, v in row.variant.items()) or "defaults"


def _status(rec: dict[str, Any]) -> str | None:
    """Why a row has no (complete) numbers, or None."""
    if "not_run" in rec:
        return f"not run: {rec['not_run']}"
    if "other_episodes" in rec:
        return f"made on {rec['other_episodes']}, not these episodes: rerun the row"
    state = rec.get("state")
    if state == "done":
        return None
    if state in (None, "queued", "running") and rec.get("job_id") is not None:
        return f"not finished (job {rec['job_id']}, {state or 'submitted'}): rerun the script to wait for it"
    if not rec:
        return "not run yet: no run of the script has had this row in --rows"
    return f"FAILED (job {rec.get('job_id')}, {state}): {rec.get('error', '?')}"


def table_lines(rows: list[Row], ledger: Ledger, options_column: bool) -> list[str]:
    head = ["curvature", "model", *(["options"] if options_column else []),
            *(f"{d} {m}" for d in ("easy", "medium", "hard", "avg") for m in ("succ", "SPL")),
            "paper avg succ / SPL", "reach %", "stop precision %", "mean steps", "collisions", "wall min", "job"]
    lines = ["| " + " | ".join(head) + " |", "| --- " * len(head) + "|"]
    for curvature in CURVATURES:
        for row in rows:
            rec = ledger.rows.get(row.id, {})
            shown = [] if "other_episodes" in rec else rec.get("table_cells", [])
            cells = {c["difficulty"]: c for c in shown if c["curvature"] == curvature}
            avg = cells.get("average", {})
            figures = [_f(cells.get(d, {}).get(m)) for d in (*DIFFICULTIES, "average") for m in ("success", "spl")]
            paper = row.paper.get(curvature) if row.paper else None
            status = _status(rec)
            job = str(rec.get("job_id", "-")) + (f" (run {rec['run']})" if "run" in rec else "") + (f": {status}" if status else "")
            lines.append("| " + " | ".join([curvature, row.name, *([_options(row)] if options_column else []), *figures,
                                            f"{paper[0]:.1f} / {paper[1]:.1f}" if paper else "-",
                                            _f(avg.get("reach")), _f(avg.get("stop_precision")),
                                            _f(avg.get("num_steps"), 0), _f(avg.get("collisions"), 1),
                                            _f(rec["wall_s"] / 60 if rec.get("wall_s") else None, 0), job]) + " |")
    return lines


def table3_lines(t3: dict[str, Any] | None, rec: dict[str, Any]) -> list[str]:
    if t3 is None:
        why = _status(rec) or "not from this row's job: rerun with --rows t1_feudalnav t3_feedback"
        return [f"Not made: {why}."]
    head = ["", *(f"{d} succ / SPL" for d in DIFFICULTIES), "avg succ / SPL", "paper avg succ / SPL"]
    cells = t3["cells"]
    pair = lambda v: f"{_f(v[0])} / {_f(v[1])}" if v else "-"  # noqa: E731
    return ["| " + " | ".join(head) + " |", "| --- " * len(head) + "|",
            "| FeudalNav (Table 1 job " + f"{t3['base_job']}) | " + " | ".join(pair(cells[d]["without"]) for d in DIFFICULTIES)
            + f" | {pair(t3['average']['without'])} | {pair(PAPER_T3['without'])} |",
            f"| + simulated partner on its {t3['rerun_episodes']} failures (job {t3['feedback_job']}) | "
            + " | ".join(pair(cells[d]["with"]) for d in DIFFICULTIES)
            + f" | {pair(t3['average']['with'])} | {pair(PAPER_T3['with'])} |",
            "| interventions per rerun trial | " + " | ".join(_f(cells[d]["interventions_per_trial"], 2) for d in DIFFICULTIES)
            + " | - | " + " / ".join(f"{PAPER_T3['interventions'][d]:.2f}" for d in DIFFICULTIES) + " |",
            "", f"{t3['recovered']} of {t3['rerun_episodes']} failures succeeded with the partner. Success and SPL pool "
            "both curvatures per difficulty; the average is the mean of the difficulty cells.", *lift_lines(t3),
            *failure_lines(t3)]


def lift_lines(t3: dict[str, Any]) -> list[str]:
    """The partner's lift on the average, with its paired interval, beside the paper's."""
    got = t3.get("lift")
    if not got:
        return []
    paper = [PAPER_T3["with"][i] - PAPER_T3["without"][i] for i in (0, 1)]
    figures = "; ".join(f"{name} {v[0]:+.1f} [{v[1]:+.1f}, {v[2]:+.1f}]" for name, v in
                        (("success", got.get("success")), ("SPL", got.get("spl"))) if v)
    return ["", f"The lift (with the partner minus without, points, 95 % interval from a paired bootstrap over the "
            f"{sum(c['episodes'] for c in t3['cells'].values())} episodes by difficulty): {figures}; the paper: "
            f"success {paper[0]:+.1f}, SPL {paper[1]:+.1f}."]


def failure_lines(t3: dict[str, Any]) -> list[str]:
    """The failures by kind and how many of each the partner turned into successes (a partner who nudges the
    agent's exploration cannot make it stop, nor stop it stopping early)."""
    kinds = t3.get("failures")
    if not kinds:
        return []
    return ["", "The failures without the partner, by kind (recovered with it):", "",
            *(f"- {FAILURE_KINDS[k]}: {v['episodes']} ({v['recovered']} recovered)" for k, v in kinds.items())]


def run_line(i: int, run: dict[str, Any], before: dict[str, Any] | None = None) -> str:
    """One run of the script in words; ``before``: the previous run shown, whose checkpoint files it compares."""
    m = run.get("machine") or {}
    old = (before or {}).get("checkpoints") or {}

    def changes(a: str, v: dict[str, Any]) -> str:
        if v.get("digest") == old.get(a, {}).get("digest") or "files" not in v or "files" not in old.get(a, {}):
            return ""
        diff = checkpoint_changes(old[a]["files"], v["files"])
        return f" (against the run above: {diff}; the other files identical)" if diff else ""

    ck = "; ".join(f"{a}: {v['path'] or 'the workers default (agent_worker/weights)'}, digest {v['digest'] or 'n/a'}"
                   + changes(a, v) for a, v in (run.get("checkpoints") or {}).items())
    workers = ", ".join(f"{w['kind']} {w['id']}" for w in run.get("workers") or [] if w.get("alive")) or "unknown"
    return (f"- run {i}: `{run.get('command')}`, " + (f"finished {run['finished']}" if run.get("finished") else "not finished")
            + f"; machine: "
            f"{m.get('cpu', '?')}, {m.get('cores_usable', '?')} usable cores; service {run.get('api')} ({workers}). "
            f"Checkpoints: {ck}.")


def run_lines(runs: list[dict[str, Any]], used: set[int]) -> list[str]:
    shown = [i for i in range(len(runs)) if i in used]
    return [run_line(i, runs[i], runs[shown[k - 1]] if k else None) for k, i in enumerate(shown)]


def markdown(ledger: Ledger, rows: list[Row]) -> str:
    """Every row the ledger holds, whichever run made it (the job column names the run)."""
    h = ledger.header
    used = {rec["run"] for rec in ledger.rows.values() if "run" in rec}
    lines = ["# The paper's tables in this world", "", "Made by these runs of the script (each row's job column names "
             "its run; job ids are those of the service that run used):", "",
             *run_lines(ledger.runs, used), "",
             f"Tables 1 and 3: {h['split']}/{h['subset']} ({h['episodes']} episodes). Table 2: "
             + (f"the fixed cut `{h['cut']['name']}`, the first {h['cut']['per_cell']} episodes of each cell of "
                f"{h['subset']} ({h['cut']['episodes']} episodes)" if h["cut"]["per_cell"] > 0 else f"all of {h['subset']}")
             + ". Success, SPL, reach and stop precision in %; reach: the path came within 1 m of the goal; stop "
             "precision: of the episodes that stopped, those within 1 m; mean steps and collisions per episode; wall: "
             "the row's job from its first episode to its last, in minutes (rows overlap where one fills the slots "
             "of another that is ending; the machine is its run's). "
             "Diagnostics are the curvature's averages (mean of its difficulty cells). Paper: its Gibson averages "
             "(NRNS protocol). Every job has seed 0: a rerun of a row gives the same numbers.", ""]
    for n, title, opts in ((1, "Table 1: FeudalNav against baselines", False),
                           (2, "Table 2: what each part adds (each row's options)", True)):
        chosen = [r for r in rows if r.table == n]
        lines += [f"## {title}", "", *table_lines(chosen, ledger, opts), ""]
        same = ledger.extra.get("same_episodes")
        if n == 2 and same:
            lines += [f"Determinism: row mpm_rgbd_cl (job {same['table2_job']}) against FeudalNav's Table 1 job "
                      f"{same['table1_job']} on the same {same['episodes']} episodes: {same['identical']} with the same "
                      "success and SPL.", ""]
        if n == 2:
            lines += ["### Each row against FeudalNav, on the same episodes", "",
                      "Row minus FeudalNav's defaults (row mpm_rgbd_cl), in points, averaged over the difficulty cells "
                      "as the table averages; 95 % interval from a paired bootstrap over episodes (resampled within "
                      "each cell); won / lost: episodes the row succeeds in and FeudalNav fails, and the reverse.", "",
                      *difference_lines(chosen, ledger.rows, "t2_mpm_rgbd_cl"), "",
                      "### The paper's findings, one by one", "",
                      "Each claim is that the second row does better than the first; the paper's difference from its "
                      "Gibson averages; here, with the 95 % paired interval. holds: the interval excludes 0 on the "
                      "paper's side; reversed: it excludes 0 on the other side; cannot tell: it holds 0; where the paper's "
                      "rows differ by under 2 points, its finding is no difference, which holds while the interval "
                      "holds 0, else the rows differ. Both verdicts take the side of the paper's success "
                      "difference; `both`: the two curvatures together, the mean of all six cells. The last column says "
                      "whether an effect of the paper's size is within the interval (no: this world's effect, "
                      "whatever its sign, is not the paper's).", "",
                      *claim_lines({r.id: r for r in rows}, ledger.rows), ""]
    t3 = ledger.rows.get("t3_feedback", {})
    made = ledger.extra.get("table3")
    if made is not None and (t3.get("state") != "done" or made.get("feedback_job") != t3.get("job_id")):
        made = None  # made from another run's jobs than the row's
    lines += ["## Table 3: the simulated partner on FeudalNav's failures", "", *table3_lines(made, t3), ""]
    return "\n".join(lines)


def refresh_from_service(api: Api, ledger: Ledger) -> None:
    """What --report-only takes again from the service where it still holds the jobs: the per-episode outcomes and
    wall times of rows recorded without them, Table 3 and the determinism check."""
    for rec in ledger.rows.values():  # rows recorded before the ledger kept per-episode outcomes and wall times
        if rec.get("state") == "done" and ("per_episode" not in rec or "wall_s" not in rec) and (
                (job := api.get(f"/jobs/{rec['job_id']}")) is not None
                and job_matches(job, rec["body"], rec.get("defaults"))):
            rec["per_episode"] = per_episode(api.episodes(rec["job_id"]))
            rec["wall_s"] = _span_s(job.get("started_at"), job.get("finished_at"))
    base, hf = ledger.rows.get("t1_feudalnav", {}), ledger.rows.get("t3_feedback", {})
    if base.get("state") == hf.get("state") == "done" and all(
            (job := api.get(f"/jobs/{rec['job_id']}")) is not None and job_matches(job, rec["body"], rec.get("defaults"))
            for rec in (base, hf)):
        ledger.extra["table3"] = table3(api, base["job_id"], hf["job_id"])
    ledger.extra["same_episodes"] = same_episodes(api, ledger) or ledger.extra.get("same_episodes")


def report_only(api: Api, out: Path) -> int:
    """--report-only: the tables again from <out>/paper_tables.json, no job submitted and no run added."""
    path = out / "paper_tables.json"
    if not path.is_file():
        print(f"--report-only: {path} does not exist: run the script without it first", file=sys.stderr)
        return 2
    body = json.loads(path.read_text())
    ledger = Ledger(path, {k: body.get(k) for k in ("command", "api", "split", "subset", "episodes", "cut", "machine",
                                                    "workers", "checkpoints", "rows_spec")})
    ledger.runs.pop()  # this invocation runs nothing
    import httpx

    try:
        refresh_from_service(api, ledger)
    except httpx.TransportError as err:  # the service is gone: the JSON's own records make the tables
        print(f"--report-only: the service at {api.base} did not answer ({err}): the tables come from the JSON "
              "alone (its stored Table 3 and per-episode outcomes)", file=sys.stderr)
    ledger.extra["finished"] = body.get("finished")
    ledger.save()
    text = markdown(ledger, list(ROWS))
    (out / "paper_tables.md").write_text(text + "\n")
    print(text)
    return 0


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--api", default="http://127.0.0.1:8000", help="the running service (default: feudalnav up's)")
    ap.add_argument("--token", default=None, help="api token (default: FEUDALNAV_API_TOKEN or <data-dir>/api_token)")
    ap.add_argument("--data-dir", type=Path, default=None, help="the api's data folder (default: FEUDALNAV_DATA_DIR or ./data)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--subset", default="standard", help="Tables 1 and 3 (default standard: 600 episodes)")
    ap.add_argument("--cut-per-cell", type=int, default=50,
                    help="Table 2 on the first N episodes of each cell of the subset (default 50; 0: the whole subset)")
    ap.add_argument("--rows", nargs="+", default=None, choices=[r.id for r in ROWS], metavar="ROW",
                    help=f"only these rows (default all): {', '.join(r.id for r in ROWS)}")
    ap.add_argument("--checkpoint", default=None, help="FeudalNav weights folder on the agent workers (default: theirs)")
    ap.add_argument("--bc-checkpoint", default=None, help="BC weights folder (bc.pt, bc.json) on the agent workers")
    ap.add_argument("--adopt", nargs="+", default=None, type=_adoption, metavar="ROW=JOB",
                    help="take these done jobs of the service as the rows (same agent, options, episodes and weights "
                         "as the row would submit, checked), e.g. t1_feudalnav=28 from bench_test_standard.py")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR, help="where paper_tables.md/.json go (default bench/results)")
    ap.add_argument("--timeout", type=float, default=0.0, help="stop waiting after this many seconds (0: never)")
    ap.add_argument("--report-only", action="store_true",
                    help="submit nothing: rewrite the tables from the JSON (Table 3, and the per-episode outcomes "
                         "and wall times of rows recorded without them, again from their jobs when the service "
                         "still holds them)")
    return ap.parse_args(argv)


def _adoption(text: str) -> tuple[str, int]:
    row, sep, job = text.partition("=")
    if not sep or row not in RUN_ORDER or not job.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROW=JOB with ROW one of {', '.join(RUN_ORDER)} and "
                                         "JOB a job id")
    return row, int(job)


def main(argv: list[str] | None = None) -> int:
    from services.service_cli import resolve_token
    from services.settings import CommonSettings

    args = parse_args(argv)
    data_dir = (args.data_dir or CommonSettings().data_dir).resolve()
    try:
        token = resolve_token(argparse.Namespace(token=args.token, data_dir=data_dir))
    except ValueError:
        if not args.report_only:
            raise
        token = ""  # --report-only makes the tables from the JSON alone when there is no service to ask
    api = Api(args.api, token)
    if args.report_only:
        return report_only(api, args.out)
    rows = [r for r in ROWS if args.rows is None or r.id in args.rows]
    cut, cut_n = write_cut(data_dir, args.split, args.subset, args.cut_per_cell)
    _, n_subset = write_cut(data_dir, args.split, args.subset, 0)
    paths = {"feudalnav": args.checkpoint, "bc": args.bc_checkpoint}
    local = {a: Path(p).resolve() if p else DEFAULT_WEIGHTS for a, p in paths.items()}
    plan = Plan(args.split, args.subset, cut, paths, local, {a: digest(a, f) for a, f in local.items()})
    header = {"command": "python bench/paper_tables.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "api": args.api, "split": args.split, "subset": args.subset, "episodes": n_subset,
              "cut": {"name": cut, "per_cell": args.cut_per_cell, "episodes": cut_n},
              "machine": machine_info(("torch", "pybullet", "eclipse-zenoh")), "workers": api.get("/workers") or [],
              "checkpoints": {a: {"path": paths[a], "digest": plan.digests[a], "files": file_digests(a, local[a])}
                              for a in paths},
              "rows_spec": [asdict(r) for r in rows]}
    ledger = Ledger(args.out / "paper_tables.json", header)
    ledger.mark_other_episodes(plan)
    if args.adopt:
        try:
            adopt_rows(api, ledger, plan, dict(args.adopt))
        except ValueError as err:
            raise SystemExit(str(err)) from None

    made: set[tuple[Any, ...]] = set()  # what this run has made already (Table 3: ~500 requests to the api)

    def report(job_ids: dict[str, int]) -> str:  # after each row: the tables so far, on disk
        if "t1_feudalnav" in job_ids and "t3_feedback" in job_ids and \
                ("t3", job_ids["t1_feudalnav"], job_ids["t3_feedback"]) not in made:
            ledger.extra["table3"] = table3(api, job_ids["t1_feudalnav"], job_ids["t3_feedback"])
            made.add(("t3", job_ids["t1_feudalnav"], job_ids["t3_feedback"]))
        pair = ("same", *(job_ids.get(r, -1) for r in ("t1_feudalnav", "t2_mpm_rgbd_cl")))
        if pair not in made and (same := same_episodes(api, ledger)) is not None:
            ledger.extra["same_episodes"] = same
            made.add(pair)
        ledger.save()
        text = markdown(ledger, list(ROWS))
        (args.out / "paper_tables.md").write_text(text + "\n")
        return text

    job_ids = run_rows(api, ledger, plan, rows, args.timeout if args.timeout > 0 else float("inf"), on_row=report)
    ledger.extra["finished"] = ledger.runs[-1]["finished"] = _now()
    print(report(job_ids))
    print(f"recorded {args.out / 'paper_tables.md'} and .json")
    bad = [r.id for r in rows if ledger.rows.get(r.id, {}).get("state") not in ("done", None)]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
