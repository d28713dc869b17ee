"""The dashboard's pages: Jinja2 templates (autoescaped, one base layout) over the scheduler's database.

- `/dashboard`: every job (state, progress, ETA, overall success/SPL), a submission form and cancel buttons
  (both post to the REST endpoints with the bearer token the person types in), check boxes to compare jobs, and
  the workers on the bus;
- `/dashboard/jobs/{id}`: Table 1, the diagnostics on the same grid, plots (success/SPL per cell, SPL against
  geodesic length, closest approach, reach / stop precision / false stops) and the episodes, failed first;
- `/dashboard/compare?jobs=4,5,6`: the jobs' Table 1 rows side by side with the difference to the first job;
- `/dashboard/leaderboard?split=&subset=`: agents ranked by success with 95 % intervals, a table per episode set
  (api/leaderboard.py);
- `/dashboard/episodes/{id}`: the episode's path over the house's floor plan with a step slider, the agent's
  landmark nodes and the interventions on them, its metrics, the first-person frames the job kept (keep_frames)
  with the agent's waypoint drawn on each and, while a human-feedback episode runs, the live partner panel.
The result pages need no JavaScript (they refresh with a meta tag while jobs run); the submission form, the cancel
buttons, the step slider, the frames' stepping (without it they are shown side by side) and the live panel do.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jinja2
from fastapi import APIRouter, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.templating import Jinja2Templates

from api.dashboard import queries
from api.episode_selection import NAME_PATTERN
from api.leaderboard import leaderboard
from api.read_cache import belongs_to_job, settled
from api.dashboard.episode_map import episode_map
from api.dashboard.frames import frame_views
from api.dashboard.plots import job_plots
from api.scheduler import Scheduler, UnknownEpisode, UnknownJob
from services.messages import HF_MODES
from services.metrics import CURVATURES, DIFFICULTIES, CellSummary, pooled_goal_auc, summarize
from services.states import JOB_ACTIVE, JOB_TERMINAL, TASK_OPEN, TASK_TERMINAL, HfMode

HERE = Path(__file__).resolve().parent
STATIC_FILES = {"dashboard.css": "text/css", "jobs.js": "text/javascript", "episode.js": "text/javascript",
                "live.js": "text/javascript", "frames.js": "text/javascript", "auth.js": "text/javascript"}
COLUMNS = (*DIFFICULTIES, "average")
MAX_COMPARED = 12
EPISODES_PER_PAGE = 100
REFRESH_S = 5


def _known(v: float | None) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


def pct(v: float | None) -> str:
    return format(v, ".1f") if _known(v) else "-"


def auc(v: float | None) -> str:
    return format(v, ".3f") if _known(v) else "-"


def signed(v: float | None) -> str:
    return format(v, "+.1f") if _known(v) else ""


def variant_text(variant: dict[str, Any]) -> str:
    """Options as KEY=VALUE words (unset ones left out)."""
    return " ".join(f"{k}={','.join(map(str, v)) if isinstance(v, (list, tuple)) else v}"
                    for k, v in sorted(variant.items()) if v is not None)


def make_templates() -> Jinja2Templates:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(HERE / "templates"), autoescape=True, auto_reload=False,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters.update(pct=pct, auc=auc, signed=signed, variant=variant_text)
    env.globals.update(COLUMNS=COLUMNS, CURVATURES=CURVATURES, DIFFICULTIES=DIFFICULTIES)
    return Jinja2Templates(env=env)


def table_rows(summary: Sequence[CellSummary]) -> list[tuple[str, list[CellSummary | None]]]:
    """Table 1's rows: (curvature, its cells for easy/medium/hard/average, None where absent)."""
    cells = {(c.curvature, c.difficulty): c for c in summary}
    return [(cv, [cells.get((cv, d)) for d in COLUMNS]) for cv in CURVATURES if any((cv, d) in cells for d in COLUMNS)]


def parse_job_ids(values: Sequence[str]) -> list[int]:
    """`jobs=4,5,6` or `jobs=4&jobs=5`: the job ids in the order given, each once; ValueError names a bad one."""
    ids: list[int] = []
    for value in values:
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            if not part.isdigit() or int(part) < 1:
                raise ValueError(f"jobs: {part!r} is not a job id")
            if int(part) not in ids:
                ids.append(int(part))
    return ids


def job_label(job: Any) -> str:
    """A job as the paper's ablation tables name a row: the agent and its variant options (and what else differs)."""
    parts = [job.agent, variant_text(job.variant)]
    if job.checkpoint:
        parts.append(f"checkpoint={Path(job.checkpoint).name}")
    if job.hf_mode != HfMode.NONE:
        parts.append(f"hf={job.hf_mode}")
    return " ".join(p for p in parts if p)


def compare_rows(summaries: Sequence[tuple[Any, Sequence[CellSummary]]]) -> list[dict[str, Any]]:
    """Per curvature, per job: the Table 1 cells and their difference to the first job's (None where undefined)."""
    out = []
    base = {(c.curvature, c.difficulty): c for c in summaries[0][1]} if summaries else {}
    for cv in CURVATURES:
        jobs = []
        for i, (job, summary) in enumerate(summaries):
            cells = {(c.curvature, c.difficulty): c for c in summary}
            row = []
            for d in COLUMNS:
                c, b = cells.get((cv, d)), base.get((cv, d))
                diff = (None, None) if i == 0 or c is None or b is None else (c.success - b.success, c.spl - b.spl)
                row.append({"cell": c, "d_success": diff[0], "d_spl": diff[1]})
            jobs.append({"job": job, "cells": row, "first": i == 0})
        if any(cell["cell"] is not None for j in jobs for cell in j["cells"]):
            out.append({"curvature": cv, "jobs": jobs})
    return out


def add_leaderboard_page(r: APIRouter, scheduler: Scheduler, page: Callable[..., HTMLResponse]) -> None:
    """/dashboard/leaderboard on `r`: the form, the boards there are, and the tables of one split and subset."""

    @r.get("/dashboard/leaderboard", response_class=HTMLResponse)
    def leaderboard_page(request: Request, split: str = Query(""), subset: str = Query("")) -> HTMLResponse:
        choices = queries.leaderboard_choices(scheduler)
        context: dict[str, Any] = {"title": "leaderboard", "split": split, "subset": subset, "choices": choices, "tables": [],
                                   "error": None}
        bad = [f"{name}: {value!r} is not a valid name (letters, digits, '_', '.', '-')"
               for name, value in (("split", split), ("subset", subset)) if value and not NAME_PATTERN.match(value)]
        if bad:
            return page(request, "leaderboard.html", 422, **{**context, "error": "; ".join(bad)})
        if split:
            context["tables"] = leaderboard(scheduler, split, subset or None)
        return page(request, "leaderboard.html", **context)


def router(scheduler: Scheduler) -> APIRouter:
    r = APIRouter(include_in_schema=False)
    templates = make_templates()

    def page(request: Request, name: str, status_code: int = 200, **context: Any) -> HTMLResponse:
        return templates.TemplateResponse(request, name, context, status_code=status_code)

    def not_found(request: Request, what: str) -> HTMLResponse:
        return page(request, "not_found.html", 404, title="not found", message=what)

    def houses_dir(request: Request) -> Path:
        return Path(request.app.state.settings.houses_dir)

    @r.get("/dashboard/static/{name}")
    def static(name: str) -> Any:
        if name not in STATIC_FILES:
            return HTMLResponse("not found", status_code=404)
        return FileResponse(HERE / "static" / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "max-age=60"})

    @r.get("/dashboard", response_class=HTMLResponse)
    def jobs_page(request: Request) -> HTMLResponse:
        jobs = queries.job_overviews(scheduler, limit=200)
        return page(request, "jobs.html", title="jobs", jobs=jobs, workers=scheduler.list_workers(),
                    refresh_s=REFRESH_S if any(j.running for j in jobs) else None,
                    agents=[a.spec.name for a in scheduler.agent_listing()], hf_modes=HF_MODES)

    @r.get("/dashboard/jobs/{job_id}", response_class=HTMLResponse)
    def job_page(request: Request, job_id: int = PathParam(ge=1), offset: int = Query(0, ge=0)) -> HTMLResponse:
        try:
            job = scheduler.job_status(job_id)
            rows = queries.metric_rows(scheduler, job_id)
        except UnknownJob:
            return not_found(request, f"no job {job_id}")
        summary = summarize(rows)
        episodes = queries.episode_page(scheduler, job_id, EPISODES_PER_PAGE, offset)
        running = job.state in JOB_ACTIVE
        settled(request, job.state in JOB_TERMINAL)
        return page(request, "job.html", title=f"job {job_id}", job=job, label=job_label(job), table=table_rows(summary),
                    goal_auc=pooled_goal_auc(rows)[0], plots=job_plots(summary, rows), episodes=episodes,
                    refresh_s=REFRESH_S if running else None)

    @r.get("/dashboard/compare", response_class=HTMLResponse)
    def compare_page(request: Request, jobs: list[str] = Query(default=[])) -> HTMLResponse:
        try:
            ids = parse_job_ids(jobs)
        except ValueError as err:
            return page(request, "compare.html", 422, title="compare", error=str(err), rows=[], jobs=[])
        if len(ids) > MAX_COMPARED:
            return page(request, "compare.html", 422, title="compare", rows=[], jobs=[],
                        error=f"jobs: at most {MAX_COMPARED} jobs at a time, got {len(ids)}")
        summaries = []
        for job_id in ids:
            try:
                summaries.append((scheduler.job_status(job_id), summarize(queries.metric_rows(scheduler, job_id))))
            except UnknownJob:
                return not_found(request, f"no job {job_id}")
        return page(request, "compare.html", title="compare", error=None, rows=compare_rows(summaries),
                    jobs=[{"job": j, "label": job_label(j), "episodes": sum(c.episodes for c in s if c.difficulty != "average")}
                          for j, s in summaries])

    @r.get("/dashboard/episodes/{episode_id}", response_class=HTMLResponse)
    def episode_page(request: Request, episode_id: int = PathParam(ge=1)) -> HTMLResponse:
        try:
            d = scheduler.episode_detail(episode_id)
        except UnknownEpisode:
            return not_found(request, f"no episode {episode_id}")
        belongs_to_job(request, d.info.job_id)  # its job's rows and the house files only
        settled(request, d.info.state in TASK_TERMINAL)
        live = scheduler.current_lease(episode_id).hf_mode == HfMode.HUMAN and d.info.state in TASK_OPEN
        metrics = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in (d.metrics or {}).items()}
        settings = request.app.state.settings
        return page(request, "episode.html", title=f"episode {episode_id}", d=d, metrics=metrics,
                    map=episode_map(d.record, d.trajectory, houses_dir(request), d.landmarks, d.interventions), live=live,
                    frames=frame_views(d.frames), frame_cap_mib=getattr(settings, "frames_max_bytes_per_job", 0) / (1 << 20))

    add_leaderboard_page(r, scheduler, page)
    return r
