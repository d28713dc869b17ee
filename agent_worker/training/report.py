"""The training report: REPORT.md plus PNG plots, written next to the exported weights."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from agent_worker.training.clusters import ALPHA_C
from agent_worker.training.config import Preset, TrainState  # the state only: the report never imports the trainer


def _plot_losses(out: Path, losses: dict[str, list[float]]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [k for k, v in losses.items() if v]
    fig, axes = plt.subplots(1, max(1, len(names)), figsize=(3.2 * max(1, len(names)), 2.8))
    for ax, k in zip(np.atleast_1d(axes), names):
        ax.plot(np.arange(1, len(losses[k]) + 1), losses[k], marker="." if len(losses[k]) < 30 else None)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "losses.png", dpi=90)
    plt.close(fig)
    return "losses.png"


def _plot_figure5(out: Path, f5: dict[str, Any]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true = np.asarray(f5["true_dist"])
    fig, ax = plt.subplots(figsize=(5, 3.5))
    bins = np.quantile(true, np.linspace(0, 1, 11))
    centres = 0.5 * (bins[1:] + bins[:-1])
    for kind, m in f5["models"].items():
        lat = np.asarray(m["latent_dist"])
        means = [lat[(true >= lo) & (true <= hi)].mean() if ((true >= lo) & (true <= hi)).any() else np.nan
                 for lo, hi in zip(bins[:-1], bins[1:])]
        ax.plot(centres, means, marker="o", label=f"{kind} (r={m['pearson']:.2f})")
    ax.set_xlabel(f"true {f5.get('distance', 'euclidean')} distance between views (m)")
    ax.set_ylabel("feature distance (binned mean)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "figure5_latent_vs_true.png", dpi=90)
    plt.close(fig)
    return "figure5_latent_vs_true.png"


def _plot_matcher(out: Path, table: list[dict[str, float]]) -> str | None:
    if not table:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    x = [f"{r['dist_lo']:g}-{r['dist_hi']:g}" for r in table]
    ax.bar(x, [r["mean_conf"] for r in table])
    ax.axhline(0.7, color="k", ls="--", lw=0.8)
    ax.set_xlabel("Euclidean distance between views (m)")
    ax.set_ylabel("mean match confidence")
    ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(out / "matcher_confidence_vs_distance.png", dpi=90)
    plt.close(fig)
    return "matcher_confidence_vs_distance.png"


def _bc_section(bc: dict[str, Any]) -> list[str]:
    """The behaviour-cloning baseline (stage ``bc``): loss per epoch and held-out action accuracy."""
    if not bc:
        return []
    f = lambda v: "n/a" if v is None or v != v else f"{v:.3f}"  # noqa: E731
    names = ("stop", "forward", "left", "right")
    conf = bc.get("confusion", [])
    return ["## BC baseline (ResNet-18 + GRU, held-out actions)", "",
            f"- goal input: {bc['input']}; {bc['legs']} legs ({bc['legs_val']} in held-out houses: {bc['held_out']}), "
            f"{bc['train_frames']} train frames, stop labels {100 * bc['train_stop_fraction']:.1f} % of them; "
            f"{bc['epochs']} epochs",
            "- loss per epoch: " + ", ".join(f"{v:.3f}" for v in bc["losses"]),
            "- held-out action accuracy per epoch: " + ", ".join(f(v) for v in bc["val_accuracy_per_epoch"]),
            f"- held-out action accuracy (4-way, teacher-forced over {bc['frames']} frames): {f(bc['accuracy'])} "
            f"(majority class {f(bc['majority_accuracy'])}; train {f(bc['train']['accuracy'])})",
            f"- stop: precision {f(bc['stop_precision'])}, recall {f(bc['stop_recall'])} ({bc['stop_frames']} stop frames)",
            "", "| true / predicted | " + " | ".join(names) + " |", "| --- " * 5 + "|",
            *(f"| {names[i]} | " + " | ".join(str(v) for v in row) + " |" for i, row in enumerate(conf)), ""]


BC_BEGIN, BC_END = "<!-- bc:begin -->", "<!-- bc:end -->"


def replace_section(report: Path, begin: str, end: str, section: str) -> None:
    """Put ``section`` (which starts with ``begin`` and ends with ``end``) into REPORT.md in place of the one between
    those markers there, or at its end; the rest of the report is kept."""
    text = report.read_text() if report.is_file() else "# FeudalNav training report\n"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    report.write_text(text)


def write_bc_section(report: Path, bc: dict[str, Any]) -> None:
    """The BC section into an existing REPORT.md (`feudalnav train --only bc`: BC beside trained FeudalNav weights)."""
    lines = _bc_section(bc)
    if lines:
        replace_section(report, BC_BEGIN, BC_END, "\n".join([BC_BEGIN, *lines, BC_END]))


def _waynet_lines(wn: dict[str, dict[str, Any]]) -> list[str]:
    return ["| variant | head | frames | held-out envs | median px error | median x px | mean px | "
            "mean-click baseline median px | Det action agrees with the click's |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
            *(f"| {k} | {v.get('head', 'regression')} | {v['frames']} | {v['held_out']} | {v['median_px']:.1f} | "
              f"{v.get('median_x_px', float('nan')):.1f} | {v['mean_px']:.1f} | "
              f"{v['baseline_mean_click_median_px']:.1f} | {v.get('det_agreement', float('nan')):.3f} |"
              for k, v in wn.items()), "",
            "Errors are in pixels of the original demonstration images. Median error after each epoch: "
            + "; ".join(f"{k}: " + ", ".join(f"{x:.1f}" for x in v.get("median_px_per_epoch", []))
                        for k, v in wn.items()), ""]


WAYNET_ADDED_BEGIN, WAYNET_ADDED_END = "<!-- waynet-added:begin -->", "<!-- waynet-added:end -->"


def write_waynet_added_section(report: Path, wn: dict[str, dict[str, Any]], seconds: dict[str, float | None]) -> None:
    """The WayNet variants `feudalnav train --only waynet` added to a trained checkpoint, into its REPORT.md."""
    if not wn:
        return
    times = ", ".join(f"{k} {s:.0f} s" for k, s in seconds.items() if s is not None)
    lines = [WAYNET_ADDED_BEGIN, "## WayNet variants added to this checkpoint (`feudalnav train --only waynet`)", "",
             "No-MPM variants trained later from the same demonstrations and index, for the ablation rows; the "
             f"weights above are unchanged. Stage times: {times or 'n/a'}.", "", *_waynet_lines(wn), WAYNET_ADDED_END]
    replace_section(report, WAYNET_ADDED_BEGIN, WAYNET_ADDED_END, "\n".join(lines))


def write_report(out: Path, preset: Preset, state: TrainState) -> Path:
    m = state.metrics
    lines = [f"# FeudalNav training report (preset `{preset.name}`)", ""]
    data = m.get("data", {})
    lines += ["## Data", "", *(f"- {k}: {v}" for k, v in data.items()), ""]
    cl = m.get("clusters", {})
    if cl:
        lines += [f"## Clusters (alpha_c = {cl.get('alpha_c', ALPHA_C):g})", "",
                  f"- clusters: {cl['clusters']:.0f}; per trajectory mean {cl['per_traj_mean']:.1f}, "
                  f"median {cl['per_traj_median']:.0f} (paper: 23 / 25 on LAVN)", "",
                  "| trajectory | clusters |", "| --- | --- |",
                  *(f"| {k} | {v} |" for k, v in list(cl["per_trajectory"].items())[:200]), ""]
    mt = m.get("matcher", {})
    if mt:
        c = mt["calibration"]
        lines += ["## Matcher confidence (ORB + ratio test + RANSAC homography)", "",
                  f"confidence = sigmoid({c['w0']:.3f} + {c['w1']:.3f} * log1p(inliers) + {c['w2']:.3f} * inlier_ratio)"
                  f", fitted on {c['n_pairs']} train pairs so that it estimates P(views within {c['radius_m']} m and "
                  f"{c['max_yaw_deg']} deg of heading).", "",
                  "| true distance (m) | pairs | mean confidence | fraction >= 0.7 |", "| --- | --- | --- | --- |",
                  *(f"| {r['dist_lo']:g}-{r['dist_hi']:g} | {r['pairs']} | {r['mean_conf']:.3f} | {r['frac_ge_0.7']:.3f} |"
                    for r in mt["distance_table"]), "",
                  "Pairs in the nearest bin are mostly turns in place (same position, another heading), which "
                  "show other things and so rightly score lower than short forward moves.", ""]
        img = _plot_matcher(out, mt["distance_table"])
        if img:
            lines += [f"![matcher]({img})", ""]
    f5 = m.get("figure5", {})
    if f5.get("pairs"):
        img = _plot_figure5(out, f5)
        rows = [(k, v["pearson"], v["spearman"]) for k, v in f5["models"].items()]
        smog = f5["models"]["smog"]["pearson"]
        unt = f5["models"]["untrained"]["pearson"]
        lines += ["## Latent distance vs true distance (Figure 5 style)", "",
                  f"{f5['pairs']} pairs of views from the same trajectory ({f5['source']} environments); "
                  + ("true distance is the geodesic distance between the two views on the house's navigation grid "
                     "(geodesics.npz, written by the sim side)." if f5.get("distance") == "geodesic" else
                     "true distance is the Euclidean distance between the recorded locations (these demonstrations "
                     "carry no geodesics.npz; `feudalnav demo-geodesics` writes them for simulator data)."), "", "| encoder | Pearson r | Spearman rho |", "| --- | --- | --- |",
                  *(f"| {k} | {p:.3f} | {s:.3f} |" for k, p, s in rows), "",
                  f"SMoG minus untrained ResNet-18: {smog - unt:+.3f} Pearson.", "", f"![figure5]({img})", ""]
    wn = m.get("waynet", {})
    if wn:
        lines += ["## WayNet (click-point prediction)", "", *_waynet_lines(wn)]
    wk = m.get("worker", {})
    if wk:
        lines += ["## Low-level worker (held-out actions)", "",
                  f"- frames: {wk['frames']} (held-out envs: {wk['held_out']}); trained "
                  f"{wk.get('steps', '?')} steps on the human click (teacher forcing)",
                  f"- classifier accuracy, human click as waypoint: {wk['accuracy']:.3f}",
                  f"- Det rule on the same clicks: {wk['det_rule_accuracy']:.3f}",
                  f"- majority class: {wk['majority_accuracy']:.3f}"]
        if "accuracy_waynet_waypoint" in wk:
            lines += [f"- with WayNet's waypoint ({wk['waynet_variant']}) instead of the click: classifier "
                      f"{wk['accuracy_waynet_waypoint']:.3f}, Det {wk['det_rule_accuracy_waynet_waypoint']:.3f}"]
        lines += [""]
    bc_lines = _bc_section(m.get("bc", {}))
    lines += [BC_BEGIN, *bc_lines, BC_END] if bc_lines else []
    if m.get("losses"):
        lines += ["## Losses", "", "SMoG trains instance-level for its first epoch, then group-level (the loss "
                  "jumps at the switch: it is a classification over the group features).", "",
                  f"![losses]({_plot_losses(out, m['losses'])})", ""]
    lines += ["## Stage times (s)", "", "| stage | seconds |", "| --- | --- |",
              *(f"| {k} | {v:.1f} |" for k, v in state.seconds.items()),
              f"| total so far | {sum(state.seconds.values()):.1f} |", ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path
