"""The page's tables and claim lines: seed summaries per row, the paper's figures beside ours
(relative changes against each table's baseline), view quality by region, SGM + DMS rules."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from dms_ray.reproduce import paper
from dms_ray.reproduce.ablation import baseline_curves, job_for
from dms_ray.reproduce.config import METRICS, SGM_RULES
from dms_ray.reproduce.stats import NOISE, Difference, Summary, mde_text, verdict_kind
from dms_ray.reproduce.verdicts import EPE, HEADERS, RowRuns, cell_verdict, row_runs

Rows = Sequence[tuple[str, tuple[str, ...]]]
NOT_RUN = "not run"


def num(v: float | None, digits: int = 2) -> str:
    return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):.{digits}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# seeds: paired comparisons (dms_ray.reproduce.verdicts)
# --------------------------------------------------------------------------------------------


def row_summaries(results: dict[str, dict[str, Any]]) -> dict[str, dict[str, Summary]]:
    """TrainJob.row -> metric -> Summary over the row's seeds (failed runs left out)."""
    return row_runs(results).summ


def _row(backbone: str, source: str, views: tuple[str, ...], steps: int = 0) -> str:
    return job_for(backbone, source, views, steps=steps).row


def runs_table(runs: RowRuns, backbone: str, source: str, rows: Rows) -> str:
    """One backbone and view source: mean ± std over seeds, n, per metric (rows not run left
    out)."""
    body = []
    for label, views in rows:
        if not runs.has(_row(backbone, source, views)):
            continue
        cells = [runs.summary(_row(backbone, source, views), m) for m in METRICS]
        body.append([label, str(max(c.n for c in cells)),
                     *[c.text(3 if m.startswith("epe") else 2) for c, m in zip(cells, METRICS)]])
    return table(["views", "n", *[HEADERS[m] for m in METRICS]], body)


def change_cell(d: Difference) -> str:
    """'−12.3 % (holds)' / '+1.0 % (noise (MDE 8.1 %))' with the paired verdict."""
    return f"{paper.pct(d.relative)} ({cell_verdict(d, short=True)})"


def trend_table(runs: RowRuns, backbones: Sequence[str], rows: Rows,
                paper_columns: dict[str, Any]) -> str:
    """Relative change of each added-views row against the r-only row, ours per backbone and
    view source (with the paired seed verdict; "not run" where the grid left it out), the
    paper's per dataset, in one table."""
    cols = [(bb, src) for bb in backbones for src in ("oracle", "generated")]
    header = ["row", "metric", *[f"ours {bb} · {src}" for bb, src in cols], *paper_columns]
    body = []
    base_views = rows[0][1]
    for label, views in rows[1:]:
        for m in EPE:
            cells = [change_cell(runs.compare(_row(bb, src, base_views), _row(bb, src, views), m))
                     if runs.has(_row(bb, src, views)) else NOT_RUN for bb, src in cols]
            theirs = [paper.pct(fn(label, m)) for fn in paper_columns.values()]
            body.append([label, HEADERS[m], *cells, *theirs])
    return table(header, body)


def trend_claims(runs: RowRuns, backbones: Sequence[str], rows: Rows, what: str) -> list[str]:
    """Per view source, backbone and EPE subset: which added-views rows lower the error beyond
    the seeds' noise ("holds"), which are within noise (with the MDE), which raise it."""
    lines = []
    base_views = rows[0][1]
    for src in ("oracle", "generated"):
        for bb in backbones:
            for m in EPE:
                base_row = _row(bb, src, base_views)
                groups: dict[str, list[str]] = {}
                for label, views in rows[1:]:
                    if not runs.has(_row(bb, src, views)):
                        continue
                    d = runs.compare(base_row, _row(bb, src, views), m)
                    kind = verdict_kind(d)
                    extra = f" ({mde_text(d)})" if kind == NOISE else ""
                    groups.setdefault(kind, []).append(
                        f"{label.split(' (')[0]} {paper.pct(d.relative)}{extra}")
                if not groups:
                    continue
                parts = "; ".join(f"{k} for {', '.join(v)}" for k, v in groups.items())
                lines.append(f"{src} views, {bb}: {HEADERS[m]} falls when {what}: {parts} "
                             f"(paired over n = {runs.summary(base_row, m).n} seeds)")
    return lines


def table5_columns() -> dict[str, Any]:
    return {f"paper {ds}": (lambda label, m, ds=ds: paper.table5_change(ds, label, m))
            for ds in paper.TABLE5}


RESCALE_PAPER_ROW = {"X=0.5 (s=-2, 3)": "X=0.5", "X=1 (s=-1, 2)": "X=1", "X=1.5 (s=2/3)": "X=1.5",
                     "X=2 (s=1/2)": "X=2", "X=3 (s=1/3)": "X=3", "all X": "all X"}


def rescale_columns() -> dict[str, Any]:
    return {"paper KITTI15 val": lambda label, m: paper.rescale_change(
        RESCALE_PAPER_ROW.get(label, label), m)}


def table6_rows(runs: RowRuns, backbones: Sequence[str], rows: Rows) -> str:
    """Stage 2 with every DMS view (the last ablation row) against r only: >3px All here, the
    paper's D1-all on the KITTI 2015 test set (Table 6)."""
    base_views, full_views = rows[0][1], rows[-1][1]
    body = []
    for bb in backbones:
        base_row = _row(bb, "oracle", base_views)
        base = runs.summary(base_row, "px3_all")
        cells = []
        for src in ("oracle", "generated"):
            if not runs.has(_row(bb, src, full_views)):
                cells.append(NOT_RUN)
                continue
            row = runs.summary(_row(bb, src, full_views), "px3_all")
            d = runs.compare(base_row, _row(bb, src, full_views), "px3_all")
            cells.append(f"{base.text(2)} → {row.text(2)}: {change_cell(d)}")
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


def curve_flattened(curve: Sequence[dict[str, float]], tol: float = 0.05) -> bool | None:
    """The mean validation EPE of the last two evaluations is within ``tol`` (relative) of the
    two before; None with fewer than four evaluations. A description of the curve, not a
    convergence test (that needs the longer runs: :func:`convergence_rows`)."""
    epe = [c["epe_all"] for c in curve if math.isfinite(c["epe_all"])]
    if len(epe) < 4:
        return None
    last, before = sum(epe[-2:]) / 2, sum(epe[-4:-2]) / 2
    return before - last <= tol * before


def convergence_word(d: Difference, factor: float) -> str:
    """The verdict on training ``factor`` times longer (same seeds, paired): **still
    improving** (lower beyond the noise), **converged (within noise, MDE x)** only when a
    paired test at (at least) twice the steps shows no gain beyond the noise, **longer is
    worse** (higher beyond it)."""
    kind = verdict_kind(d)
    if kind == "holds":
        return "still improving"
    if kind == "reversed":
        return "longer is worse (no gain)"
    if kind == NOISE:
        if factor >= 2:
            return f"converged (within noise, {mde_text(d)})"
        return f"no gain beyond the noise at {factor:g}× the steps ({mde_text(d)})"
    return kind


def convergence_rows(runs: RowRuns, backbones: Sequence[str], steps: int, long_steps: int
                     ) -> list[tuple[str, Summary, Summary, Difference, str]]:
    """Per backbone: the r-only row's held-out EPE All at ``steps`` and at ``long_steps`` (the
    same seeds trained longer), their paired difference and :func:`convergence_word`."""
    out = []
    for bb in backbones:
        short_row, long_row = _row(bb, "oracle", ("r",)), _row(bb, "oracle", ("r",), long_steps)
        d = runs.compare(short_row, long_row, "epe_all")
        word = convergence_word(d, long_steps / steps if steps else 0.0)
        out.append((bb, runs.summary(short_row, "epe_all"), runs.summary(long_row, "epe_all"),
                    d, word))
    return out


def convergence_table(runs: RowRuns, backbones: Sequence[str], steps: int,
                      long_steps: int) -> str:
    body = []
    for bb, short, long, d, word in convergence_rows(runs, backbones, steps, long_steps):
        interval = (f"[{_signed(d.lo)}, {_signed(d.hi)}]" if math.isfinite(d.lo) else "n < 2")
        mde = _signed(d.mde).lstrip("+") if math.isfinite(d.mde) else "n/a"
        body.append([bb, f"{short.text(3)} (n {short.n})", f"{long.text(3)} (n {long.n})",
                     _signed(d.diff), interval, mde, f"**{word}**"])
    return table(["backbone", f"EPE All, {steps} steps", f"EPE All, {long_steps} steps",
                  "paired change", "paired 95 % interval", "MDE (80 % power)", "verdict"], body)


def _signed(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:+.3f}".replace("-", "−")


def convergence_claims(results: dict[str, dict[str, Any]], backbones: Sequence[str],
                       steps: int = 0, long_steps: int = 0,
                       runs: RowRuns | None = None) -> list[str]:
    """One line per backbone: with ``long_steps``, whether training the r-only row longer
    lowers its held-out EPE beyond the noise (paired per seed, :func:`convergence_rows`);
    without, only the shape of its validation curve (:func:`curve_flattened`: never called
    converged). Each line gives the mean curve. ``runs``: :func:`row_runs` of ``results`` when
    the caller already has it."""
    lines = []
    curves = baseline_curves(results)
    long_curves = baseline_curves(results, long_steps) if long_steps else {}
    judged = ({bb: (short, long, d, word) for bb, short, long, d, word in
               convergence_rows(runs if runs is not None else row_runs(results),
                                backbones, steps, long_steps)}
              if long_steps else {})
    for bb in backbones:
        runs_bb = long_curves.get(bb) or curves.get(bb, [])
        if not runs_bb:
            continue
        path = " → ".join(num(sum(r["curve"][i]["epe_all"] for r in runs_bb) / len(runs_bb), 2)
                          for i in range(min(len(r["curve"]) for r in runs_bb)))
        if bb in judged and judged[bb][1].n:
            short, long, d, word = judged[bb]
            lines.append(f"r-only {bb} at {steps} steps: **{word}** from {long_steps} steps "
                         f"(paired over {d.n} seed(s)): held-out EPE All {short.text(3)} "
                         f"against {long.text(3)}; mean change {paper.pct(d.relative)} "
                         f"(mean validation EPE along the {long_steps}-step runs: {path})")
            continue
        flags = [curve_flattened(r["curve"]) for r in runs_bb]
        word = ("yes" if all(f is True for f in flags) else "no" if all(f is False for f in flags)
                else "partly" if any(f is True for f in flags) else "not measured")
        lines.append(f"r-only {bb}: validation curve flat at the end (the last two validation "
                     f"EPEs within 5 % of the two before; {len(runs_bb)} seed(s)): {word}; not "
                     "called converged without longer runs to test against (mean EPE along "
                     f"training: {path})")
    return lines
