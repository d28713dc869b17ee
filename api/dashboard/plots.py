"""The job page's plots as plain data (bars, points, lines, ticks in SVG pixel coordinates) for the templates.

Drawn server-side without a plotting library: a page of 600 episodes renders in milliseconds, the plots are
SVG elements a test (or a person) can inspect, and the api imports nothing heavy. `templates/_plot.html`
turns a `Plot` into an `<svg>`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from services.metrics import CURVATURES, DIFFICULTIES, CellSummary
from services.nav_types import SUCCESS_DISTANCE_M

WIDTH, HEIGHT = 480, 270
LEFT, RIGHT, TOP, BOTTOM = 48, 12, 42, 46  # the title and a row of legend above the plotting area
SERIES = ("s0", "s1", "s2")  # CSS classes of the series colours (dashboard.css)


@dataclass(frozen=True)
class Bar:
    x: float
    y: float
    w: float
    h: float
    cls: str
    tip: str


@dataclass(frozen=True)
class Point:
    x: float
    y: float
    cls: str
    tip: str


@dataclass(frozen=True)
class Line:
    x1: float
    y1: float
    x2: float
    y2: float
    cls: str


@dataclass(frozen=True)
class Label:
    x: float
    y: float
    text: str
    anchor: str = "middle"
    cls: str = ""


@dataclass
class Plot:
    name: str  # the element id suffix: plot-<name>
    title: str
    x_label: str
    y_label: str
    width: int = WIDTH
    height: int = HEIGHT
    bars: list[Bar] = field(default_factory=list)
    points: list[Point] = field(default_factory=list)
    lines: list[Line] = field(default_factory=list)
    labels: list[Label] = field(default_factory=list)
    legend: list[tuple[str, str]] = field(default_factory=list)  # (series class, text)
    note: str = ""  # a caption under the plot

    @property
    def x0(self) -> float:
        return LEFT

    @property
    def x1(self) -> float:
        return self.width - RIGHT

    @property
    def y0(self) -> float:  # the bottom of the plotting area (SVG y grows downward)
        return self.height - BOTTOM

    @property
    def y1(self) -> float:
        return TOP

    def sx(self, v: float, lo: float, hi: float) -> float:
        return self.x0 + (v - lo) / (hi - lo) * (self.x1 - self.x0)

    def sy(self, v: float, lo: float, hi: float) -> float:
        return self.y0 - (v - lo) / (hi - lo) * (self.y0 - self.y1)

    def y_axis(self, lo: float, hi: float, ticks: Iterable[float], fmt: str = "{:g}") -> None:
        for t in ticks:
            y = self.sy(t, lo, hi)
            self.lines.append(Line(self.x0, y, self.x1, y, "grid"))
            self.labels.append(Label(self.x0 - 5, y + 4, fmt.format(t), "end", "tick"))

    def x_axis(self, lo: float, hi: float, ticks: Iterable[float], fmt: str = "{:g}") -> None:
        for t in ticks:
            x = self.sx(t, lo, hi)
            self.lines.append(Line(x, self.y0, x, self.y0 + 4, "axis"))
            self.labels.append(Label(x, self.y0 + 16, fmt.format(t), "middle", "tick"))


def nice_ticks(hi: float, n: int = 5) -> list[float]:
    """0, step, 2 step, ... covering hi with about n steps of 1, 2 or 5 x 10^k."""
    if not math.isfinite(hi) or hi <= 0:
        return [0.0, 1.0]
    raw = hi / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    return [round(i * step, 10) for i in range(int(math.ceil(hi / step - 1e-9)) + 1)]


def _known(v: float | None) -> bool:
    return v is not None and not math.isnan(v)


def cell_bars(name: str, title: str, summary: Sequence[CellSummary], series: Sequence[tuple[str, str]], y_label: str = "%",
              note: str = "") -> Plot:
    """Grouped bars on Table 1's grid: one group per (curvature, difficulty or average) cell, a bar per series
    (a CellSummary field in percent); undefined figures get no bar and a '-' label."""
    plot = Plot(name, title, "", y_label, note=note, legend=[(SERIES[i], label) for i, (_, label) in enumerate(series)])
    cells = {(c.curvature, c.difficulty): c for c in summary}
    groups = [(cv, d) for cv in CURVATURES for d in (*DIFFICULTIES, "average") if (cv, d) in cells]
    plot.y_axis(0, 100, range(0, 101, 20))
    if not groups:
        plot.labels.append(Label((plot.x0 + plot.x1) / 2, (plot.y0 + plot.y1) / 2, "no results yet", "middle", "muted"))
        return plot
    gap = 10.0  # between curvature blocks
    blocks = len({cv for cv, _ in groups})
    slot = (plot.x1 - plot.x0 - gap * (blocks - 1)) / len(groups)
    bar_w = slot * 0.8 / len(series)
    x = plot.x0
    previous = None
    for cv, d in groups:
        if previous is not None and previous != cv:
            x += gap
        previous = cv
        c = cells[(cv, d)]
        for i, (attr, label) in enumerate(series):
            v = getattr(c, attr)
            bx = x + slot * 0.1 + i * bar_w
            if _known(v):
                top = plot.sy(max(0.0, min(100.0, v)), 0, 100)
                plot.bars.append(Bar(bx, top, bar_w - 1, plot.y0 - top, SERIES[i], f"{cv} {d}: {label} {v:.1f}"))
            else:
                plot.labels.append(Label(bx + bar_w / 2, plot.y0 - 3, "-", "middle", "tick"))
        plot.labels.append(Label(x + slot / 2, plot.y0 + 14, "avg" if d == "average" else d, "middle", "tick"))
        x += slot
    # the curvature under its block
    for cv in CURVATURES:
        xs = [i for i, (c, _) in enumerate(groups) if c == cv]
        if xs:
            block_start = plot.x0 + xs[0] * slot + (gap if cv != groups[0][0] else 0)
            plot.labels.append(Label(block_start + len(xs) * slot / 2, plot.y0 + 30, cv.capitalize(), "middle", "axis-label"))
    return plot


def spl_vs_geodesic(rows: Sequence[Mapping[str, object]]) -> Plot:
    """SPL (%) of each episode against its geodesic (shortest path) length, a colour per curvature."""
    plot = Plot("spl-geodesic", "SPL against the episode's geodesic length", "geodesic length (m)", "SPL %",
                legend=[(SERIES[i], cv) for i, cv in enumerate(CURVATURES)])
    lengths = [float(r["length_shortest"]) for r in rows]  # type: ignore[arg-type]
    hi = max([10.0, *lengths])
    ticks = nice_ticks(hi)
    hi = ticks[-1]
    plot.x_axis(0, hi, ticks)
    plot.y_axis(0, 100, range(0, 101, 20))
    for r, length in zip(rows, lengths):
        spl = 100.0 * float(r["spl"])  # type: ignore[arg-type]
        cls = SERIES[CURVATURES.index(str(r["curvature"]))] if r["curvature"] in CURVATURES else SERIES[2]
        plot.points.append(Point(plot.sx(length, 0, hi), plot.sy(spl, 0, 100), cls,
                                 f"{r.get('episode_key')}: {length:.2f} m, SPL {spl:.1f}, success {float(r['success']):.0f}"))  # type: ignore[arg-type]
    if not rows:
        plot.labels.append(Label((plot.x0 + plot.x1) / 2, (plot.y0 + plot.y1) / 2, "no results yet", "middle", "muted"))
    return plot


def closest_approach(rows: Sequence[Mapping[str, object]], bin_m: float = 0.5) -> Plot:
    """Histogram of the closest approach to the goal (m), stacked by curvature, with the 1 m success radius."""
    plot = Plot("closest", "Closest approach to the goal", "closest distance to the goal (m)", "episodes",
                legend=[(SERIES[i], cv) for i, cv in enumerate(CURVATURES)])
    known = [(str(r["curvature"]), float(r["min_euclidean_to_goal"])) for r in rows  # type: ignore[arg-type]
             if r.get("min_euclidean_to_goal") is not None and math.isfinite(float(r["min_euclidean_to_goal"]))]  # type: ignore[arg-type]
    unknown = len(rows) - len(known)
    top = max([5.0, *(d for _, d in known)])
    nbins = int(math.ceil(top / bin_m - 1e-9))
    hi = nbins * bin_m
    counts = {cv: [0] * nbins for cv in CURVATURES}
    for cv, d in known:
        counts.setdefault(cv, [0] * nbins)[min(int(d / bin_m), nbins - 1)] += 1
    peak = max([1, *(sum(counts[cv][b] for cv in counts) for b in range(nbins))])
    yt = nice_ticks(peak, 4)
    ymax = yt[-1]
    plot.y_axis(0, ymax, yt)
    plot.x_axis(0, hi, nice_ticks(hi))
    w = (plot.x1 - plot.x0) / nbins
    for b in range(nbins):
        base = 0
        for i, cv in enumerate(CURVATURES):
            n = counts[cv][b]
            if n:
                y_top, y_base = plot.sy(base + n, 0, ymax), plot.sy(base, 0, ymax)
                plot.bars.append(Bar(plot.x0 + b * w + 0.5, y_top, w - 1, y_base - y_top, SERIES[i],
                                     f"{cv}: {n} episodes within {b * bin_m:g}-{(b + 1) * bin_m:g} m"))
            base += n
    x = plot.sx(SUCCESS_DISTANCE_M, 0, hi)
    plot.lines.append(Line(x, plot.y0, x, plot.y1, "radius"))
    plot.labels.append(Label(x + 3, plot.y1 + 10, f"{SUCCESS_DISTANCE_M:g} m", "start", "radius-label"))
    within = sum(1 for _, d in known if d <= SUCCESS_DISTANCE_M)
    plot.note = (f"{within} of {len(known)} episodes came within {SUCCESS_DISTANCE_M:g} m (reach)"
                 + (f"; {unknown} without the figure (older results)" if unknown else ""))
    return plot


def job_plots(summary: Sequence[CellSummary], rows: Sequence[Mapping[str, object]]) -> list[Plot]:
    """Every plot of a job page, in page order."""
    return [
        cell_bars("cells", "Success and SPL per cell", summary, (("success", "Succ"), ("spl", "SPL"))),
        spl_vs_geodesic(rows),
        closest_approach(rows),
        cell_bars("diagnostics", "Reach, stop precision and false stops per cell", summary,
                  (("reach", "Reach"), ("stop_precision", "StopPrec"), ("false_stop_rate", "FalseStop")),
                  note="Reach: % of episodes within 1 m at some step; StopPrec: % of stops within 1 m; "
                       "FalseStop: % of episodes that stopped beyond 1 m; '-': undefined (no stop)"),
    ]

