"""The results dashboard: server-rendered HTML over the same scheduler the REST api uses (pages need no token).

- ``/dashboard``: every job (state, progress, ETA, overall success/SPL) and the workers on the bus;
- ``/dashboard/jobs/{id}``: the job's Table 1 (success/SPL per curvature x difficulty, and the average), the
  navigation diagnostics on the same grid (reach, stop precision, false-stop rate, goal-confidence AUC), its
  per-state counts and its episodes (metrics, state, last error), refreshing itself while the job runs;
- ``/dashboard/episodes/{id}``: one episode's metrics, its trajectory drawn in the floor plane (start, goal,
  path, collisions) and the interventions it received; while an episode of a human-feedback job runs, the live
  partner panel: the robot's view, the goal, the agent's landmark graph, and toward/away buttons that POST
  /jobs/{id}/interventions with the bearer token the person types in.
No template engine: plain HTML with escaped values, so the result pages work from any browser or curl; only the
live partner panel needs JavaScript (it polls GET /episodes/{id}/live twice a second).
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Sequence
from typing import Any

from fastapi import APIRouter, Path, Query
from fastapi.responses import HTMLResponse

from api.scheduler import Scheduler, UnknownEpisode, UnknownJob
from services.metrics import CURVATURES, DIFFICULTIES, CellSummary, pooled_goal_auc, summarize

STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;margin:.6em 0}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}td.l,th.l{text-align:left}
a{color:#05c;text-decoration:none}.bar{background:#eee;width:8em;height:.8em;display:inline-block}
.bar span{background:#4a4;height:100%;display:block}.muted{color:#888}
"""


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value))


def _page(title: str, body: str, refresh_s: int | None = None) -> HTMLResponse:
    meta = f'<meta http-equiv="refresh" content="{refresh_s}">' if refresh_s else ""
    return HTMLResponse(f"<!doctype html><html><head><meta charset='utf-8'>{meta}<title>{_e(title)}</title>"
                        f"<style>{STYLE}</style></head><body><p><a href='/dashboard'>feudalnav</a> · "
                        f"<a href='/docs'>api</a></p><h1>{_e(title)}</h1>{body}</body></html>")


def _not_found(what: str) -> HTMLResponse:
    page = _page("not found", f"<p>{_e(what)}</p>")
    page.status_code = 404
    return page


def _pct(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"


def table1_html(summary: Sequence[CellSummary]) -> str:
    """The paper's Table 1 layout: Succ / SPL per difficulty and their average, one row per curvature."""
    cells = {(c.curvature, c.difficulty): c for c in summary}
    cols = (*DIFFICULTIES, "average")
    head = "".join(f"<th colspan=2>{c.capitalize()}</th>" for c in cols)
    sub = "".join("<th>Succ</th><th>SPL</th>" for _ in cols)
    rows = []
    for curv in CURVATURES:
        if not any((curv, d) in cells for d in cols):
            continue
        tds = "".join(f"<td>{_pct(cells[(curv, d)].success)}</td><td>{_pct(cells[(curv, d)].spl)}</td>"
                      if (curv, d) in cells else "<td>-</td><td>-</td>" for d in cols)
        rows.append(f"<tr><th class=l>{curv.capitalize()}</th>{tds}</tr>")
    if not rows:
        return "<p class=muted>no results yet</p>"
    return f"<table><tr><th></th>{head}</tr><tr><th></th>{sub}</tr>{''.join(rows)}</table>"


def diagnostics_html(summary: Sequence[CellSummary], goal_auc: float | None = None) -> str:
    """Reach / stop precision / false-stop rate (%) and goal-confidence AUC, on Table 1's grid; '-': undefined."""
    cells = {(c.curvature, c.difficulty): c for c in summary}
    cols = (*DIFFICULTIES, "average")
    head = "".join(f"<th colspan=4>{c.capitalize()}</th>" for c in cols)
    sub = "".join("<th>Reach</th><th>StopPrec</th><th>FalseStop</th><th>AUC</th>" for _ in cols)
    rows = []
    for curv in CURVATURES:
        if not any((curv, d) in cells for d in cols):
            continue
        tds = []
        for d in cols:
            c = cells.get((curv, d))
            if c is None:
                tds.append("<td>-</td>" * 4)
            else:
                auc = "-" if math.isnan(c.goal_auc) else f"{c.goal_auc:.3f}"
                tds.append(f"<td>{_pct(c.reach)}</td><td>{_pct(c.stop_precision)}</td><td>{_pct(c.false_stop_rate)}</td><td>{auc}</td>")
        rows.append(f"<tr><th class=l>{curv.capitalize()}</th>{''.join(tds)}</tr>")
    if not rows:
        return ""
    job = "" if goal_auc is None or math.isnan(goal_auc) else f"<p>goal-confidence AUC over all steps: {goal_auc:.3f}</p>"
    return (f"<table><tr><th></th>{head}</tr><tr><th></th>{sub}</tr>{''.join(rows)}</table><p class=muted>Reach: the path came "
            "within 1 m of the goal (% of episodes); StopPrec: stops within 1 m (% of stops); FalseStop: stops beyond 1 m "
            "(% of episodes); AUC: ROC AUC of the agent's goal-match confidence against being within 1 m, over the steps</p>" + job)


def trajectory_svg(trajectory: Sequence[Sequence[float]], goal: tuple[float, float] | None, size: int = 360) -> str:
    """The path in the floor plane (y up), start green, goal red with its 1 m success circle, collisions orange."""
    pts = [(float(r[0]), float(r[1])) for r in trajectory]
    if goal is not None:
        pts_all = [*pts, (goal[0] - 1, goal[1] - 1), (goal[0] + 1, goal[1] + 1)]
    else:
        pts_all = pts
    if not pts_all:
        return ""
    xs, ys = [p[0] for p in pts_all], [p[1] for p in pts_all]
    span = max(max(xs) - min(xs), max(ys) - min(ys), 1.0) * 1.1
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    s = size / span

    def px(x: float, y: float) -> str:
        return f"{(x - cx) * s + size / 2:.1f},{size / 2 - (y - cy) * s:.1f}"

    parts = [f"<svg xmlns='http://www.w3.org/2000/svg' width='{size}' height='{size}' style='border:1px solid #ccc'>"]
    if goal is not None:
        gx, gy = px(*goal).split(",")
        parts.append(f"<circle cx='{gx}' cy='{gy}' r='{s:.1f}' fill='#fdd' stroke='#d44'/>")
        parts.append(f"<circle cx='{gx}' cy='{gy}' r='4' fill='#d22'/>")
    if pts:
        parts.append(f"<polyline fill='none' stroke='#36c' stroke-width='1.5' points='{' '.join(px(*p) for p in pts)}'/>")
        for r in trajectory:
            if len(r) > 4 and r[4]:
                x, y = px(float(r[0]), float(r[1])).split(",")
                parts.append(f"<circle cx='{x}' cy='{y}' r='2.5' fill='#f90'/>")
        sx, sy = px(*pts[0]).split(",")
        parts.append(f"<circle cx='{sx}' cy='{sy}' r='4' fill='#2a2'/>")
    parts.append("</svg>")
    return "".join(parts)


LIVE_PANEL = """
<h2>live: you are the human partner</h2>
<p id=live-status class=muted>waiting for the episode to start...</p>
<div style="display:flex;gap:1em;flex-wrap:wrap">
<figure><img id=live-view width=320 height=240 alt="robot's view"><figcaption>the robot's view</figcaption></figure>
<figure><img id=live-goal width=320 height=240 alt="goal"><figcaption>the goal</figcaption></figure>
<figure><svg id=live-graph width=320 height=240 style="border:1px solid #ccc"></svg>
<figcaption>its landmark graph (dead reckoning; click a node)</figcaption></figure></div>
<p>token <input id=live-token type=password size=28 placeholder="data/api_token"> node <select id=live-node></select>
<button onclick="send('toward')">toward (explore there again)</button> <button onclick="send('away')">away (avoid it)</button>
<span id=live-msg></span></p>
<script>
const EP=__EP__, JOB=__JOB__, KEY=__KEY__;
const $=id=>document.getElementById(id);
$('live-token').value=sessionStorage.getItem('feudalnav_token')||'';
let running=false;
function draw(nodes,current){
  const svg=$('live-graph'), sel=$('live-node'), keep=sel.value;
  if(!nodes.length){svg.innerHTML='';return;}
  const xs=nodes.map(n=>n.x_m), ys=nodes.map(n=>n.y_m);
  const x0=Math.min(...xs), x1=Math.max(...xs), y0=Math.min(...ys), y1=Math.max(...ys);
  const sc=Math.min(280/Math.max(x1-x0,1), 200/Math.max(y1-y0,1));
  const px=n=>[20+(n.x_m-x0)*sc, 220-(n.y_m-y0)*sc];
  let g='';
  for(let i=1;i<nodes.length;i++){const [a,b]=px(nodes[i-1]),[c,d]=px(nodes[i]);g+=`<line x1=${a} y1=${b} x2=${c} y2=${d} stroke=#bbb />`;}
  for(const n of nodes){const [a,b]=px(n);const cur=n.node_id===current;
    g+=`<g style="cursor:pointer" onclick="$('live-node').value=${n.node_id}"><circle cx=${a} cy=${b} r=9 fill=${cur?'#d33':'#48c'} />`
      +`<text x=${a} y=${b+4} font-size=10 text-anchor=middle fill=#fff>${n.node_id}</text></g>`;}
  svg.innerHTML=g;
  sel.innerHTML=nodes.map(n=>`<option value=${n.node_id}>${n.node_id}${n.node_id===current?' (here)':''}</option>`).join('');
  if(keep!=='' && nodes.some(n=>String(n.node_id)===keep)) sel.value=keep;
}
async function poll(){
  try{
    const r=await fetch(`/episodes/${EP}/live`); const v=await r.json();
    if(r.ok){ running=true;
      $('live-status').textContent=`step ${v.step_index} · ${v.landmarks.length} landmark nodes · at node ${v.current_node ?? '-'}`;
      $('live-view').src='data:image/jpeg;base64,'+v.view_jpeg; $('live-goal').src='data:image/jpeg;base64,'+v.goal_jpeg;
      draw(v.landmarks, v.current_node);
    } else { $('live-status').textContent=v.message||r.statusText; if(running && r.status===409){location.reload();return;} }
  }catch(e){ $('live-status').textContent='api unreachable: '+e; }
  setTimeout(poll,500);
}
async function send(kind){
  const token=$('live-token').value.trim(); sessionStorage.setItem('feudalnav_token',token);
  const node=$('live-node').value; if(node===''){ $('live-msg').textContent='no landmark node yet'; return; }
  const r=await fetch(`/jobs/${JOB}/interventions`,{method:'POST',headers:{'Authorization':'Bearer '+token,'Content-Type':'application/json'},
    body:JSON.stringify({episode_key:KEY,node_id:Number(node),kind:kind})});
  const j=await r.json().catch(()=>({}));
  $('live-msg').textContent=r.ok?`sent: ${kind} node ${j.node_id}`:`refused (${r.status}): ${j.message||JSON.stringify(j)}`;
}
poll();
</script>
"""


def live_panel(episode_id: int, job_id: int, episode_key: str) -> str:
    """The human partner's panel of one episode (values are JSON literals in the script, '</' escaped)."""
    key = json.dumps(episode_key).replace("</", "<\\/")
    return LIVE_PANEL.replace("__EP__", str(int(episode_id))).replace("__JOB__", str(int(job_id))).replace("__KEY__", key)


def _overall(summary: Sequence[CellSummary]) -> tuple[float | None, float | None, int]:
    cells = [c for c in summary if c.difficulty != "average"]
    n = sum(c.episodes for c in cells)
    if not n:
        return None, None, 0
    return (sum(c.success * c.episodes for c in cells) / n, sum(c.spl * c.episodes for c in cells) / n, n)


def router(scheduler: Scheduler) -> APIRouter:
    r = APIRouter(include_in_schema=False)

    @r.get("/dashboard", response_class=HTMLResponse)
    def jobs_page() -> HTMLResponse:
        rows = []
        jobs_list = scheduler.list_jobs(limit=200)
        for job in jobs_list:
            succ, spl, n = _overall(summarize(scheduler.result_rows(job.id)))
            eta = "-" if job.eta_s is None else f"{job.eta_s:.0f} s"
            variant = ", ".join(f"{k}={v}" for k, v in job.variant.items())
            rows.append(
                f"<tr><td><a href='/dashboard/jobs/{job.id}'>{job.id}</a></td><td class=l>{_e(job.agent)}"
                f"<span class=muted> {_e(variant)}</span></td><td class=l>{_e(job.split)}/{_e(job.subset or 'all')}</td>"
                f"<td class=l>{_e(job.state)}</td><td class=l><span class=bar><span style='width:{100 * job.progress:.0f}%'>"
                f"</span></span> {sum(job.counts.get(k, 0) for k in ('done', 'failed'))}/{job.total}</td><td>{eta}</td>"
                f"<td>{n}</td><td>{_pct(succ)}</td><td>{_pct(spl)}</td><td class=l>{_e(job.hf_mode)}</td></tr>")
        jobs = ("<table><tr><th>job</th><th class=l>agent</th><th class=l>episodes</th><th class=l>state</th>"
                "<th class=l>progress</th><th>ETA</th><th>results</th><th>Succ %</th><th>SPL %</th>"
                "<th class=l>feedback</th></tr>" + "".join(rows) + "</table>") if rows else "<p class=muted>no jobs yet</p>"
        workers = scheduler.list_workers()
        wrows = "".join(f"<tr><td class=l>{_e(w.id)}</td><td class=l>{_e(w.kind)}</td><td class=l>{'alive' if w.alive else 'gone'}"
                        f"</td><td>{w.leases}</td><td class=l>{_e(w.last_seen)}</td></tr>" for w in workers)
        wtable = ("<table><tr><th class=l>worker</th><th class=l>kind</th><th class=l>state</th><th>leases</th>"
                  f"<th class=l>last seen</th></tr>{wrows}</table>") if workers else "<p class=muted>no workers seen</p>"
        running = any(j.state in ("queued", "running") for j in jobs_list)
        return _page("jobs", f"{jobs}<h2>workers</h2>{wtable}", refresh_s=5 if running else None)

    @r.get("/dashboard/jobs/{job_id}", response_class=HTMLResponse)
    def job_page(job_id: int = Path(ge=1), offset: int = Query(0, ge=0)) -> HTMLResponse:
        try:
            job = scheduler.job_status(job_id)
        except UnknownJob:
            return _not_found(f"no job {job_id}")
        results = scheduler.result_rows(job_id)
        summary = summarize(results)
        counts = ", ".join(f"{k} {v}" for k, v in sorted(job.counts.items()) if v)
        page = scheduler.list_episodes(job_id, None, 100, offset)
        rows = "".join(
            f"<tr><td><a href='/dashboard/episodes/{e.id}'>{_e(e.episode_key)}</a></td><td class=l>{_e(e.curvature)}</td>"
            f"<td class=l>{_e(e.difficulty)}</td><td class=l>{_e(e.state)}</td><td>{_pct(None if e.success is None else 100 * e.success)}</td>"
            f"<td>{_pct(None if e.spl is None else 100 * e.spl)}</td><td>{e.attempts}</td><td class=l>{_e(e.last_error)}</td></tr>"
            for e in page.items)
        more = f"<p><a href='/dashboard/jobs/{job_id}?offset={page.next_offset}'>next page</a></p>" if page.next_offset else ""
        body = (f"<p>agent <b>{_e(job.agent)}</b> {_e(job.variant or '')} · checkpoint {_e(job.checkpoint or 'default')} · "
                f"{_e(job.split)}/{_e(job.subset or 'all')} · feedback {_e(job.hf_mode)} · state <b>{_e(job.state)}</b> · "
                f"{counts} · <a href='/jobs/{job_id}/results.csv'>CSV</a> · <a href='/jobs/{job_id}/results'>JSON</a></p>"
                f"<h2>Table 1</h2>{table1_html(summary)}{diagnostics_html(summary, pooled_goal_auc(results)[0])}<h2>episodes ({page.total})</h2><table><tr><th class=l>episode</th>"
                "<th class=l>curvature</th><th class=l>difficulty</th><th class=l>state</th><th>Succ</th><th>SPL</th>"
                f"<th>attempts</th><th class=l>last error</th></tr>{rows}</table>{more}")
        return _page(f"job {job_id}", body, refresh_s=5 if job.state in ("queued", "running") else None)

    @r.get("/dashboard/episodes/{episode_id}", response_class=HTMLResponse)
    def episode_page(episode_id: int = Path(ge=1)) -> HTMLResponse:
        try:
            d = scheduler.episode_detail(episode_id)
        except UnknownEpisode:
            return _not_found(f"no episode {episode_id}")
        goal = None
        goals = d.record.get("goals") or []
        if goals and isinstance(goals[0], dict) and "position" in goals[0]:
            gp = goals[0]["position"]
            goal = (float(gp[0]), -float(gp[2]))  # habitat y-up position -> floor plane
        metrics = "".join(f"<tr><th class=l>{_e(k)}</th><td>{_e(round(v, 3) if isinstance(v, float) else v)}</td></tr>"
                          for k, v in (d.metrics or {}).items())
        notes = "".join(f"<tr><td>{n.node_id}</td><td class=l>{_e(n.kind)}</td><td class=l>{_e(n.source)}</td>"
                        f"<td class=l>{_e(n.created_at)}</td></tr>" for n in d.interventions)
        body = (f"<p>job <a href='/dashboard/jobs/{d.info.job_id}'>{d.info.job_id}</a> · {_e(d.info.episode_key)} · "
                f"{_e(d.info.curvature)}/{_e(d.info.difficulty)} · state {_e(d.info.state)}</p>"
                + (f"<table>{metrics}</table>" if metrics else "<p class=muted>no result yet</p>")
                + (trajectory_svg(d.trajectory, goal) if d.trajectory else "")
                + (f"<h2>interventions</h2><table><tr><th>node</th><th class=l>kind</th><th class=l>source</th>"
                   f"<th class=l>at</th></tr>{notes}</table>" if notes else ""))
        if scheduler.current_lease(episode_id).hf_mode == "human" and d.info.state in ("queued", "leased"):
            body += live_panel(episode_id, d.info.job_id, d.info.episode_key)
        return _page(f"episode {episode_id}", body)

    return r
