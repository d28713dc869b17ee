"""The paired parts of bench/paper_tables.py: each row's per-episode outcomes, each Table 2 row's difference to
FeudalNav on the same episodes, the paper's findings claim by claim, and Table 3's lift, each with a 95 % interval
from a paired bootstrap over episodes (services.paired_stats: resampled within each difficulty cell, 10 000 times,
seed 0, so a rerun on the same jobs prints the same intervals)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from services.metrics import CURVATURES
from services.paired_stats import PairedDifference, pair_by_key, paired_bootstrap

METRICS = ("success", "spl")
EQUAL_POINTS = 2.0  # a paper difference under this many points of success is read as "no difference"


def per_episode(episodes: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """A job's finished episodes as {episode_key: [curvature, difficulty, success, spl]} (what the ledger keeps, so
    the intervals can be made again without the service)."""
    return {e["episode_key"]: [e["curvature"], e["difficulty"], float(e["success"]), round(float(e["spl"]), 5)]
            for e in episodes if e.get("success") is not None and e.get("spl") is not None}


BOTH = "both"  # a claim over both curvatures: the mean of all six cells


def _values(rec: dict[str, Any], curvature: str | None, metric: str) -> dict[str, tuple[str, float]]:
    """episode_key -> (stratum, value): the difficulty cell of one curvature; with BOTH, every curvature x difficulty
    cell; with None, the difficulty pooled over both curvatures, as Table 3 pools them."""
    i = 2 + METRICS.index(metric)
    eps = (rec.get("per_episode") or {}).items()
    if curvature == BOTH:
        return {k: (f"{v[0]}/{v[1]}", v[i]) for k, v in eps}
    return {k: (v[1], v[i]) for k, v in eps if curvature is None or v[0] == curvature}


def compare(a: dict[str, Any], b: dict[str, Any], curvature: str | None, metric: str) -> PairedDifference | None:
    """Row b minus row a on the episodes of `curvature` (None: both curvatures, by difficulty) both have; None
    when they share none."""
    strata = pair_by_key(_values(a, curvature, metric), _values(b, curvature, metric))
    return paired_bootstrap(strata) if strata else None


def _ci(d: PairedDifference | None, scale: float = 100.0) -> str:
    if d is None:
        return "-"
    return f"{scale * d.difference:+.1f} [{scale * d.low:+.1f}, {scale * d.high:+.1f}]"


def difference_lines(rows: list[Any], ledger_rows: dict[str, dict[str, Any]], reference: str) -> list[str]:
    """Each Table 2 row minus the reference row (FeudalNav's defaults) on the same episodes, per curvature."""
    ref = ledger_rows.get(reference, {})
    if not ref.get("per_episode"):
        return [f"Paired differences: not made (row {reference} has no per-episode outcomes)."]
    head = ["curvature", "model", "episodes", "succ - FeudalNav [95 % CI]", "SPL - FeudalNav [95 % CI]",
            "episodes won / lost (success)"]
    lines = ["| " + " | ".join(head) + " |", "| --- " * len(head) + "|"]
    for curvature in CURVATURES:
        for row in rows:
            rec = ledger_rows.get(row.id, {})
            if row.id == reference or not rec.get("per_episode") or "other_episodes" in rec:
                continue
            succ, spl = (compare(ref, rec, curvature, m) for m in METRICS)
            won = f"{succ.better} / {succ.worse}" if succ else "-"
            lines.append(f"| {curvature} | {row.name} | {succ.episodes if succ else 0} | {_ci(succ)} | {_ci(spl)} | {won} |")
    return lines


@dataclass(frozen=True)
class Claim:
    text: str
    baseline: str  # row ids: the claim is that `treatment` does better than `baseline` (paper sign +1)
    treatment: str


CLAIMS: tuple[Claim, ...] = (
    Claim("the memory proxy map helps (Det worker, RGBD WayNet)", "t2_nompm_rgbd_det", "t2_mpm_rgbd_det"),
    Claim("the memory proxy map helps (Det worker, 3-frame RGBD WayNet)", "t2_nompm_3rgbd_det", "t2_mpm_3rgbd_det"),
    Claim("the classifier worker beats the Det rule (MPM, RGBD)", "t2_mpm_rgbd_det", "t2_mpm_rgbd_cl"),
    Claim("RGBD WayNet input beats RGB (no MPM, Det)", "t2_nompm_rgb_det", "t2_nompm_rgbd_det"),
    Claim("RGBD WayNet input beats RGB (MPM, classifier; not a paper row)", "t2_mpm_rgb_cl", "t2_mpm_rgbd_cl"),
    Claim("3 frames help WayNet with the Det rule (MPM)", "t2_mpm_rgbd_det", "t2_mpm_3rgbd_det"),
    Claim("1 frame beats 3 with the classifier worker (MPM)", "t2_mpm_3rgbd_cl", "t2_mpm_rgbd_cl"),
    Claim("FeudalNav beats BC (Table 1, all episodes)", "t1_bc", "t1_feudalnav"),
    Claim("goal detection: the learned goal head beats the keypoint matcher (ORB for SuperGlue; not a paper row)",
          "t2_matcher_orb", "t2_mpm_rgbd_cl"),
)


def paper_difference(rows_by_id: dict[str, Any], claim: Claim, curvature: str) -> float | None:
    """The paper's success difference (treatment - baseline, points) for the claim, from its Gibson averages (BOTH:
    the mean of its two curvatures' differences)."""
    a, b = rows_by_id[claim.baseline].paper, rows_by_id[claim.treatment].paper
    if a is None or b is None:
        return None
    if curvature == BOTH:
        return sum(b[c][0] - a[c][0] for c in CURVATURES) / len(CURVATURES)
    return b[curvature][0] - a[curvature][0]


def claim_lines(rows_by_id: dict[str, Any], ledger_rows: dict[str, dict[str, Any]]) -> list[str]:
    """The paper's findings one by one: its difference, ours with the interval, and whether the finding holds here
    (the interval excludes 0 on the paper's side), is reversed (excludes it on the other) or cannot be told; where
    the paper's rows differ by under EQUAL_POINTS, its finding is "no difference", which holds while the interval
    holds 0. Both verdicts take the side of the paper's success difference."""
    head = ["claim", "curvature", "paper succ diff", "here succ diff [95 % CI]", "here SPL diff [95 % CI]", "success",
            "SPL", "paper's succ diff in the interval"]
    lines = ["| " + " | ".join(head) + " |", "| --- " * len(head) + "|"]
    for claim in CLAIMS:
        a, b = ledger_rows.get(claim.baseline, {}), ledger_rows.get(claim.treatment, {})
        for curvature in (*CURVATURES, BOTH):
            paper = paper_difference(rows_by_id, claim, curvature)
            if not a.get("per_episode") or not b.get("per_episode") or "other_episodes" in a or "other_episodes" in b:
                lines.append(f"| {claim.text} | {curvature} | {_num(paper)} | not both rows run | - | - | - | - |")
                continue
            succ, spl = (compare(a, b, curvature, m) for m in METRICS)
            sign = 1 if paper is None or paper >= EQUAL_POINTS else -1 if paper <= -EQUAL_POINTS else 0
            inside = "-" if paper is None or succ is None else "yes" if 100 * succ.low <= paper <= 100 * succ.high else "no"
            lines.append(f"| {claim.text} | {curvature} | {_num(paper)} | {_ci(succ)} | {_ci(spl)} | "
                         f"{succ.verdict(sign) if succ else '-'} | {spl.verdict(sign) if spl else '-'} | {inside} |")
    return lines


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:+.1f}"


def lift(base: dict[str, list[Any]], reruns: dict[str, list[Any]]) -> dict[str, list[float]]:
    """Table 3's lift (with the partner minus without, the reruns replacing the failures), per metric as
    [difference, low, high] in points: paired over the base job's episodes, by difficulty (both curvatures pooled)."""
    merged = {k: reruns.get(k, v) for k, v in base.items()}
    out: dict[str, list[float]] = {}
    for metric in METRICS:
        d = compare({"per_episode": base}, {"per_episode": merged}, None, metric)
        if d is not None:
            out[metric] = [100 * d.difference, 100 * d.low, 100 * d.high]
    return out


__all__ = ["CLAIMS", "Claim", "claim_lines", "compare", "difference_lines", "lift", "per_episode"]
