"""How far EPE All can move when the extra views help only where the source cannot see.

The DMS views are meant for the pixels the right view does not see (occluded or out of frame,
the paper's Sec. 3): there r has no correct match and another view can have one. If training
with them made those pixels exactly as accurate as the visible ones and changed nothing else,
EPE All would fall by

    ceiling = (E_hidden − EPE_visible · N_hidden) / (EPE All · N_all)

of the r-only run's EPE All, where hidden = occluded ∪ out of frame (disjoint masks here,
``dms_ray.data.synthetic.masks_for``), E_hidden = EPE Occ · N_occ + EPE Oof · N_oof and
EPE_visible is the mean over the other pixels. ``share`` = E_hidden / (EPE All · N_all) is the
hidden pixels' part of the error. The minimum does not stop at the hidden pixels: it lets the
other views replace r wherever their error is lower, so :func:`visible_change` measures what
the views did to the pixels r sees.

The paper's side has no pixel counts; what its Table 5 does give is ΔAll / ΔOcc (relative
changes): the share of the EPE All error the occluded pixels would have to carry for the change
in EPE Occ alone to explain the change in EPE All. These are measurements of the run's own
r-only rows, a bound on what the views could buy on this data, not a claim about KITTI.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from dms_ray.reproduce import paper
from dms_ray.reproduce.ablation import job_for
from dms_ray.reproduce.config import ABLATION_ROWS
from dms_ray.reproduce.verdicts import RowRuns

OPPOSITE = "opposite signs"  # EPE All and EPE Occ moved apart: no share explains it


def _mean(values: Sequence[float]) -> float:
    vals = [v for v in values if math.isfinite(v)]
    return sum(vals) / len(vals) if vals else math.nan


def baseline_shares(results: Mapping[str, Mapping[str, Any]], backbone: str
                    ) -> dict[str, float]:
    """Mean over the seeds of the r-only runs of ``backbone`` (NaN when it has none):
    ``occ_pct`` / ``oof_pct`` (pixels), ``ratio`` (EPE of the hidden pixels / EPE All),
    ``share`` and ``ceiling`` (module docstring)."""
    row = job_for(backbone, "oracle", ABLATION_ROWS[0][1]).row
    per_run = []
    for r in results.values():
        m = r.get("metrics")
        if r.get("row") != row or not m or not m.get("n_all") or not m.get("epe_all"):
            continue
        total = m["epe_all"] * m["n_all"]
        n_hidden = m["n_occ"] + m["n_oof"]
        e_hidden = m["epe_occ"] * m["n_occ"] + m["epe_oof"] * m["n_oof"]
        visible = visible_epe(m)
        per_run.append({
            "occ_pct": 100 * m["n_occ"] / m["n_all"], "oof_pct": 100 * m["n_oof"] / m["n_all"],
            "ratio": e_hidden / n_hidden / m["epe_all"], "share": e_hidden / total,
            "ceiling": (e_hidden - visible * n_hidden) / total})
    keys = ("occ_pct", "oof_pct", "ratio", "share", "ceiling")
    return {k: _mean([p[k] for p in per_run]) for k in keys}


def visible_epe(metrics: Mapping[str, float]) -> float:
    """EPE over the pixels r sees (neither occluded nor out of frame) of one run's metrics."""
    n_hidden = metrics["n_occ"] + metrics["n_oof"]
    e_hidden = metrics["epe_occ"] * metrics["n_occ"] + metrics["epe_oof"] * metrics["n_oof"]
    return (metrics["epe_all"] * metrics["n_all"] - e_hidden) / (metrics["n_all"] - n_hidden)


def visible_change(results: Mapping[str, Mapping[str, Any]], base_row: str, row: str) -> float:
    """Relative change of the mean visible-pixel EPE from ``base_row`` to ``row`` over the seeds
    both finished (NaN when none): do the views cost accuracy where r alone supervises?"""
    def by_seed(name: str) -> dict[int, float]:
        return {int(r.get("seed", 0)): visible_epe(r["metrics"]) for r in results.values()
                if r.get("row") == name and r.get("metrics", {}).get("n_all")}

    a, b = by_seed(base_row), by_seed(row)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return math.nan
    base = sum(a[s] for s in seeds) / len(seeds)
    return paper.relative(base, sum(b[s] for s in seeds) / len(seeds))


def ceiling_table(results: Mapping[str, Mapping[str, Any]], runs: RowRuns,
                  backbones: Sequence[str]) -> str:
    """Per backbone, this run's r-only shares and ceiling beside the observed change with every
    view (oracle and generated), then the paper's Table 5 datasets."""
    from dms_ray.reproduce.tables import NOT_RUN, num, table

    base_views, full_label, full_views = ABLATION_ROWS[0][1], *ABLATION_ROWS[-1]
    body = []
    for bb in backbones:
        s = baseline_shares(results, bb)
        changes, needed = [], math.nan
        for src in ("oracle", "generated"):
            row = job_for(bb, src, full_views).row
            if not runs.has(row):
                changes.append(NOT_RUN)
                continue
            d_all = runs.compare(job_for(bb, src, base_views).row, row, "epe_all")
            d_occ = runs.compare(job_for(bb, src, base_views).row, row, "epe_occ")
            vis = visible_change(results, job_for(bb, src, base_views).row, row)
            changes.append(f"{paper.pct(d_all.relative)} / {paper.pct(d_occ.relative)} / "
                           f"{paper.pct(vis)}")
            if src == "oracle" and d_occ.relative:
                needed = d_all.relative / d_occ.relative
        body.append([f"ours {bb}", f"{num(s['occ_pct'], 1)} / {num(s['oof_pct'], 1)}",
                     num(s["ratio"]), paper.pct(s["share"]).lstrip("+"),
                     paper.pct(-s["ceiling"]), *changes,
                     paper.pct(needed).lstrip("+") if needed >= 0 else OPPOSITE])
    for ds, rows in paper.TABLE5.items():
        d_all = paper.table5_change(ds, full_label, "epe_all")
        d_occ = paper.table5_change(ds, full_label, "epe_occ")
        ratio = rows[ABLATION_ROWS[0][0]][1] / rows[ABLATION_ROWS[0][0]][0]  # EPE Occ / All
        needed = d_all / d_occ if d_occ else math.nan
        body.append([f"paper PASMnet {ds}", "–", num(ratio), "–", "–",
                     f"{paper.pct(d_all)} / {paper.pct(d_occ)} / –", "–",
                     paper.pct(needed).lstrip("+")])
    return table(["r-only", "Occ / Oof pixels %", "EPE hidden / EPE All",
                  "hidden share of the EPE All error", "ceiling on the EPE All change",
                  f"observed r → {full_label}, EPE All / Occ / visible (oracle)",
                  "(generated)",
                  "ΔAll / ΔOcc (oracle): the Occ share the change needs if only Occ changed"],
                 body)


def ceiling_claims(results: Mapping[str, Mapping[str, Any]], runs: RowRuns,
                   backbones: Sequence[str]) -> list[str]:
    """One line per backbone: the ceiling against the paper's headline EPE All change."""
    full_label = ABLATION_ROWS[-1][0]
    theirs = {ds: paper.table5_change(ds, full_label, "epe_all") for ds in paper.TABLE5}
    lines = []
    for bb in backbones:
        s = baseline_shares(results, bb)
        if not math.isfinite(s["ceiling"]):
            continue
        lines.append(
            f"{bb}: the pixels r cannot see (occluded {s['occ_pct']:.1f} % + out of frame "
            f"{s['oof_pct']:.1f} %) carry {100 * s['share']:.1f} % of the r-only EPE All error "
            f"(their EPE is {s['ratio']:.2f}× EPE All); views that made them as accurate as the visible "
            f"pixels, and changed nothing else, would move EPE All by at most "
            f"{paper.pct(-s['ceiling'])}; of the paper's {full_label} EPE All changes, "
            + _against(theirs, s["ceiling"]) + _visible_note(results, bb, full_label))
    return lines


def _visible_note(results: Mapping[str, Mapping[str, Any]], backbone: str, label: str) -> str:
    """How the oracle full row changed the visible pixels' EPE (where only r supervised)."""
    views = dict(ABLATION_ROWS)[label]
    vis = visible_change(results, job_for(backbone, "oracle", ABLATION_ROWS[0][1]).row,
                         job_for(backbone, "oracle", views).row)
    if not math.isfinite(vis):
        return ""
    return (f"; with oracle {label} the EPE of the pixels r sees changed by {paper.pct(vis)} "
            "(mean over the paired seeds)")


def _against(theirs: Mapping[str, float], ceiling: float) -> str:
    """Which of the paper's changes lie beyond ``ceiling`` (a fraction, > 0 = a fall)."""
    beyond = [f"{ds} {paper.pct(v)}" for ds, v in theirs.items() if -v > ceiling]
    within = [f"{ds} {paper.pct(v)}" for ds, v in theirs.items() if -v <= ceiling]
    parts = ([f"{', '.join(beyond)} lie beyond that ceiling"] if beyond else []) + (
        [f"{', '.join(within)} within it"] if within else [])
    return "; ".join(parts)
