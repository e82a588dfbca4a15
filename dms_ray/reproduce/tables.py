"""The page's tables and claim lines: seed summaries per row, the paper's figures beside ours
(relative changes against each table's baseline), view quality by region, SGM + DMS rules."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from dms_ray.reproduce import paper
from dms_ray.reproduce.ablation import baseline_curves, job_for
from dms_ray.reproduce.config import METRICS, SGM_RULES
from dms_ray.reproduce.stats import Summary, difference, lower_verdict, summarize

HEADERS = {"epe_all": "EPE All", "epe_occ": "EPE Occ", "epe_oof": "EPE Oof",
           "px3_all": ">3px All", "px3_occ": ">3px Occ", "px3_oof": ">3px Oof"}
EPE = ("epe_all", "epe_occ", "epe_oof")
Rows = Sequence[tuple[str, tuple[str, ...]]]


def num(v: float | None, digits: int = 2) -> str:
    return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):.{digits}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# seeds
# --------------------------------------------------------------------------------------------


def row_summaries(results: dict[str, dict[str, Any]]) -> dict[str, dict[str, Summary]]:
    """TrainJob.row -> metric -> Summary over the row's seeds (failed runs left out)."""
    by_row: dict[str, list[dict[str, float]]] = {}
    for r in results.values():
        if "metrics" in r:
            by_row.setdefault(r["row"], []).append(r["metrics"])
    return {row: {m: summarize([x.get(m, math.nan) for x in ms]) for m in METRICS}
            for row, ms in by_row.items()}


def _summary(summ: dict[str, dict[str, Summary]], backbone: str, source: str,
             views: tuple[str, ...], metric: str) -> Summary:
    row = summ.get(job_for(backbone, source, views).row, {})
    return row.get(metric, Summary(math.nan, math.nan, 0))


def runs_table(summ: dict[str, dict[str, Summary]], backbone: str, source: str,
               rows: Rows) -> str:
    """One backbone and view source: mean ± std over seeds, n, per metric."""
    body = []
    for label, views in rows:
        cells = [_summary(summ, backbone, source, views, m) for m in METRICS]
        body.append([label, str(max(c.n for c in cells)),
                     *[c.text(3 if m.startswith("epe") else 2) for c, m in zip(cells, METRICS)]])
    return table(["views", "n", *[HEADERS[m] for m in METRICS]], body)


def trend_word(base: Summary, row: Summary, short: bool = False) -> str:
    """The page's word for ``lower_verdict``: holds / reversed / (within) noise / n < 2."""
    verdict = lower_verdict(base, row)
    words = {"lower": "holds", "higher": "reversed", "within noise": "noise" if short else verdict}
    return words.get(verdict, verdict)


def change_cell(base: Summary, row: Summary) -> str:
    """'−12.3 % (holds)' with the verdict of Welch's interval."""
    return f"{paper.pct(difference(base, row).relative)} ({trend_word(base, row, short=True)})"


def trend_table(summ: dict[str, dict[str, Summary]], backbones: Sequence[str], rows: Rows,
                paper_columns: dict[str, Any]) -> str:
    """Relative change of each added-views row against the r-only row, ours per backbone and
    view source (with the seed verdict), the paper's per dataset, in one table."""
    cols = [(bb, src) for bb in backbones for src in ("oracle", "generated")]
    header = ["row", "metric", *[f"ours {bb} · {src}" for bb, src in cols], *paper_columns]
    body = []
    base_views = rows[0][1]
    for label, views in rows[1:]:
        for m in EPE:
            cells = [change_cell(_summary(summ, bb, src, base_views, m),
                                 _summary(summ, bb, src, views, m)) for bb, src in cols]
            theirs = [paper.pct(fn(label, m)) for fn in paper_columns.values()]
            body.append([label, HEADERS[m], *cells, *theirs])
    return table(header, body)


def trend_claims(summ: dict[str, dict[str, Summary]], backbones: Sequence[str], rows: Rows,
                 what: str) -> list[str]:
    """Per view source, backbone and EPE subset: which added-views rows lower the error beyond
    the seeds' spread ("holds"), which are within noise, which raise it."""
    lines = []
    base_views = rows[0][1]
    for src in ("oracle", "generated"):
        for bb in backbones:
            for m in EPE:
                base = _summary(summ, bb, src, base_views, m)
                groups: dict[str, list[str]] = {}
                for label, views in rows[1:]:
                    row = _summary(summ, bb, src, views, m)
                    groups.setdefault(trend_word(base, row), []).append(
                        f"{label.split(' (')[0]} {paper.pct(difference(base, row).relative)}")
                parts = "; ".join(f"{k} for {', '.join(v)}" for k, v in groups.items())
                lines.append(f"{src} views, {bb}: {HEADERS[m]} falls when {what}: {parts} "
                             f"(r-only runs: n = {base.n})")
    return lines


def table5_columns() -> dict[str, Any]:
    return {f"paper {ds}": (lambda label, m, ds=ds: paper.table5_change(ds, label, m))
            for ds in paper.TABLE5}


RESCALE_PAPER_ROW = {"X=0.5 (s=-2, 3)": "X=0.5", "X=1 (s=-1, 2)": "X=1", "X=1.5 (s=2/3)": "X=1.5",
                     "X=2 (s=1/2)": "X=2", "X=3 (s=1/3)": "X=3", "all X": "all X"}


def rescale_columns() -> dict[str, Any]:
    return {"paper KITTI15 val": lambda label, m: paper.rescale_change(
        RESCALE_PAPER_ROW.get(label, label), m)}


def table6_rows(summ: dict[str, dict[str, Summary]], backbones: Sequence[str],
                rows: Rows) -> str:
    """Stage 2 with every DMS view (the last ablation row) against r only: >3px All here, the
    paper's D1-all on the KITTI 2015 test set (Table 6)."""
    base_views, full_views = rows[0][1], rows[-1][1]
    body = []
    for bb in backbones:
        base = _summary(summ, bb, "oracle", base_views, "px3_all")
        cells = []
        for src in ("oracle", "generated"):
            row = _summary(summ, bb, src, full_views, "px3_all")
            cells.append(f"{base.text(2)} → {row.text(2)}: {change_cell(base, row)}")
        theirs = paper.TABLE6_D1.get(bb)
        body.append([bb, *cells, (f"{theirs[0]:.2f} → {theirs[1]:.2f}: "
                                  f"{paper.pct(paper.relative(*theirs))}") if theirs else "–"])
    return table(["backbone", f"ours >3px All, r → {rows[-1][0]} (oracle)",
                  "ours (generated)", "paper D1-all, KITTI15 test"], body)


# --------------------------------------------------------------------------------------------
# views, holes, SGM
# --------------------------------------------------------------------------------------------


def views_table(rows: Sequence[dict[str, Any]]) -> str:
    """Whole-image quality per view with the paper's CARLA and KITTI 2015 figures beside it."""
    body = []
    for r in rows:
        carla = paper.CARLA.get(r["view"])
        kitti = paper.TABLE2["KITTI15"].get(r["view"])
        body.append([r["view"], f"{r['position']:+.3g}", str(r["n"]), num(r["dms_psnr"]),
                     num(r["dms_ssim"], 3), num(r["copy_psnr"]), num(r["copy_ssim"], 3),
                     num(r["warp_sgm_psnr"]), num(r["warp_sgm_ssim"], 3),
                     num(r["warp_gt_psnr"]), num(r["warp_gt_ssim"], 3),
                     f"{carla[0]:.2f} / {carla[1]:.2f}" if carla else "–",
                     f"{kitti[0]:.2f} / {kitti[1]:.2f}" if kitti else "–"])
    return table(["view", "s", "n", "DMS PSNR", "DMS SSIM", "copy PSNR", "copy SSIM",
                  "SGM warp PSNR", "SGM warp SSIM", "exact warp PSNR", "exact warp SSIM",
                  "paper CARLA PSNR / SSIM", "paper KITTI15 PSNR / SSIM"], body)


def holes_table(rows: Sequence[dict[str, Any]]) -> str:
    body = [[r["view"], num(r["hole_percent"], 1), r["method"], num(r["psnr_seen"]),
             num(r["psnr_holes"]), num(r["ssim_seen"], 3), num(r["ssim_holes"], 3),
             num(r["l1_seen"], 1), num(r["l1_holes"], 1)] for r in rows]
    return table(["view", "holes %", "method", "PSNR seen", "PSNR holes", "SSIM seen",
                  "SSIM holes", "L1 seen", "L1 holes"], body)


def holes_claims(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Per view: does DMS beat the SGM and the exact warp inside the holes (PSNR)?"""
    by = {(r["view"], r["method"]): r for r in rows}
    lines = []
    for view in dict.fromkeys(r["view"] for r in rows):
        d, s, e = (by.get((view, k)) for k in ("DMS", "SGM warp", "exact warp"))
        if not (d and s and e):
            continue
        lines.append(
            f"{view}: in the holes ({num(d['hole_percent'], 1)} % of pixels) DMS beats the SGM "
            f"warp: {'yes' if d['psnr_holes'] > s['psnr_holes'] else 'no'}, the exact warp: "
            f"{'yes' if d['psnr_holes'] > e['psnr_holes'] else 'no'} (PSNR DMS "
            f"{num(d['psnr_holes'])}, SGM warp {num(s['psnr_holes'])}, exact warp "
            f"{num(e['psnr_holes'])} dB; where the source sees: DMS {num(d['psnr_seen'])}, "
            f"SGM warp {num(s['psnr_seen'])} dB)")
    return lines


SGM_COLS = ("d1_all", "d1_occ", "d1_oof", "epe_all", "epe_occ", "epe_oof")


def sgm_label(name: str) -> tuple[str, str]:
    """(method label, views) of an SGM section entry."""
    if name == "sgm":
        return "SGM", "l, r"
    _, rule, src = name.split(" ")
    word = "per-pixel minimum (paper)" if rule == "min" else "visible_mean (this project)"
    return f"SGM + DMS, {word}", f"l, r + ll, rr, c ({src})"


def sgm_table(m: dict[str, dict[str, float]]) -> str:
    base = m["sgm"]["d1_all"]
    body = []
    for name, v in m.items():
        label, views = sgm_label(name)
        change = "" if name == "sgm" else f" ({paper.pct(paper.relative(base, v['d1_all']))})"
        body.append([label, views, num(v["density"], 1), num(v["epe_sparse"], 3),
                     num(v["d1_all"]) + change,
                     *[num(v[c], 3 if c.startswith("epe") else 2) for c in SGM_COLS[1:]],
                     num(v["seconds_per_scene"], 2)])
    d1 = paper.TABLE6_D1["sgm"]
    body.append(["paper Table 6 (KITTI15 test)", "SGM → SGM + DMS", "–", "–",
                 f"{d1[0]:.2f} → {d1[1]:.2f} ({paper.pct(paper.relative(*d1))})",
                 *["–"] * (len(SGM_COLS) - 1), "–"])
    return table(["method", "views", "density %", "sparse EPE",
                  *[c.replace("_", " ") for c in SGM_COLS], "s / scene"], body)


def sgm_claims(m: dict[str, dict[str, float]]) -> list[str]:
    base = m["sgm"]
    lines = []
    for rule in SGM_RULES:
        for src in ("oracle", "generated"):
            v = m.get(f"sgm+dms {rule} {src}")
            if v is None:
                continue
            label = sgm_label(f"sgm+dms {rule} {src}")[0]
            lines.append(f"{label}, {src} views, beats SGM on D1 All: "
                         f"{'yes' if v['d1_all'] < base['d1_all'] else 'no'} "
                         f"({num(base['d1_all'])} → {num(v['d1_all'])} %, "
                         f"{paper.pct(paper.relative(base['d1_all'], v['d1_all']))}; paper "
                         f"{paper.pct(paper.relative(*paper.TABLE6_D1['sgm']))}); EPE Occ "
                         f"{num(base['epe_occ'], 3)} → {num(v['epe_occ'], 3)}")
    return lines


# --------------------------------------------------------------------------------------------
# convergence of the r-only runs
# --------------------------------------------------------------------------------------------


def converged(curve: Sequence[dict[str, float]], tol: float = 0.05) -> bool | None:
    """The mean validation EPE of the last two evaluations is within ``tol`` (relative) of the
    two before; None with fewer than four evaluations."""
    epe = [c["epe_all"] for c in curve if math.isfinite(c["epe_all"])]
    if len(epe) < 4:
        return None
    last, before = sum(epe[-2:]) / 2, sum(epe[-4:-2]) / 2
    return before - last <= tol * before


# "within noise" is not called converged: at n = 3 a mean 10-15 % lower can be within it
_CONVERGENCE_WORDS = {"lower": "still improving", "higher": "converged (longer is worse)",
                      "within noise": "no gain beyond the noise"}


def convergence_rows(summ: dict[str, dict[str, Summary]], backbones: Sequence[str],
                     steps: int, long_steps: int) -> list[tuple[str, Summary, Summary, str]]:
    """Per backbone: the r-only row's held-out EPE All at ``steps`` and at ``long_steps`` (the
    same seeds trained longer) and the verdict: **still improving** when the longer runs are
    lower beyond the seed noise (Welch's 95 % interval), **no gain beyond the noise** when they
    are not, **converged (longer is worse)** when they are higher beyond it."""
    out = []
    for bb in backbones:
        short = _summary(summ, bb, "oracle", ("r",), "epe_all")
        row = summ.get(job_for(bb, "oracle", ("r",), steps=long_steps).row, {})
        long = row.get("epe_all", Summary(math.nan, math.nan, 0))
        verdict = lower_verdict(short, long)
        out.append((bb, short, long, _CONVERGENCE_WORDS.get(verdict, verdict)))
    return out


def convergence_table(summ: dict[str, dict[str, Summary]], backbones: Sequence[str],
                      steps: int, long_steps: int) -> str:
    body = []
    for bb, short, long, verdict in convergence_rows(summ, backbones, steps, long_steps):
        d = difference(short, long)
        interval = (f"[{_signed(d.lo)}, {_signed(d.hi)}]" if math.isfinite(d.lo) else "n < 2")
        body.append([bb, f"{short.text(3)} (n {short.n})", f"{long.text(3)} (n {long.n})",
                     _signed(d.diff), interval, f"**{verdict}**"])
    return table(["backbone", f"EPE All, {steps} steps", f"EPE All, {long_steps} steps",
                  "change", "95 % interval", "verdict"], body)


def _signed(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:+.3f}".replace("-", "−")


def convergence_claims(results: dict[str, dict[str, Any]], backbones: Sequence[str],
                       steps: int = 0, long_steps: int = 0,
                       summ: dict[str, dict[str, Summary]] | None = None) -> list[str]:
    """One line per backbone: with ``long_steps``, whether training the r-only row longer
    lowers its held-out EPE beyond the noise (:func:`convergence_rows`); without, whether its
    validation curve flattened (:func:`converged`). Each line gives the mean curve. ``summ``:
    :func:`row_summaries` of ``results`` when the caller already has it."""
    lines = []
    curves = baseline_curves(results)
    long_curves = baseline_curves(results, long_steps) if long_steps else {}
    judged = ({bb: (short, long, verdict) for bb, short, long, verdict in
               convergence_rows(summ if summ is not None else row_summaries(results),
                                backbones, steps, long_steps)}
              if long_steps else {})
    for bb in backbones:
        runs = long_curves.get(bb) or curves.get(bb, [])
        if not runs:
            continue
        path = " → ".join(num(sum(r["curve"][i]["epe_all"] for r in runs) / len(runs), 2)
                          for i in range(min(len(r["curve"]) for r in runs)))
        if bb in judged and judged[bb][1].n:
            short, long, verdict = judged[bb]
            lines.append(f"r-only {bb} at {steps} steps: **{verdict}** from {long_steps} steps: "
                         f"held-out EPE All {short.text(3)} against {long.text(3)}; mean "
                         f"{paper.pct(paper.relative(short.mean, long.mean))} "
                         f"({long.n} seed(s); mean validation EPE along the {long_steps}-step "
                         f"runs: {path})")
            continue
        flags = [converged(r["curve"]) for r in runs]
        word = ("yes" if all(f is True for f in flags) else "no" if all(f is False for f in flags)
                else "partly" if any(f is True for f in flags) else "not measured")
        lines.append(f"r-only {bb} converged (the last two validation EPEs within 5 % of the two "
                     f"before; {len(runs)} seed(s)): {word} (mean EPE along training: {path})")
    return lines
