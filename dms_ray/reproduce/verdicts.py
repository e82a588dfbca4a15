"""Per-seed runs of each table row, the paired comparisons behind every stage-2 verdict, and
the summary of what holds, what is within noise (with its MDE) and what reversed: on the page
(:func:`summary_lines`) and for the README (:func:`readme_summary`, from ``results.json``).

Every stage-2 row of the reproduction is trained once per seed in ``train_seeds``, and within
a backbone the runs of one seed share their initial weights and batch order, so two rows are
compared seed by seed (:func:`~dms_ray.reproduce.stats.paired_difference`); rows that share
no seed (a hand-edited ``results.json``, failed runs) fall back to Welch's interval.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from dms_ray.reproduce import paper
from dms_ray.reproduce.ablation import job_for
from dms_ray.reproduce.config import ABLATION_ROWS, METRICS, RESCALE_ROWS
from dms_ray.reproduce.stats import (
    HOLDS,
    NOISE,
    REVERSED,
    Difference,
    Summary,
    difference,
    mde_text,
    paired_difference,
    summarize,
    verdict,
    verdict_kind,
)

Rows = Sequence[tuple[str, tuple[str, ...]]]
EPE = ("epe_all", "epe_occ", "epe_oof")
HEADERS = {"epe_all": "EPE All", "epe_occ": "EPE Occ", "epe_oof": "EPE Oof",
           "px3_all": ">3px All", "px3_occ": ">3px Occ", "px3_oof": ">3px Oof"}
_EMPTY = Summary(math.nan, math.nan, 0)


@dataclass(frozen=True)
class RowRuns:
    """``seeds``: TrainJob.row -> metric -> {seed: value} of the finished runs; ``summ``: the
    same as :class:`Summary` per row and metric (mean ± std over the seeds)."""

    seeds: dict[str, dict[str, dict[int, float]]]
    summ: dict[str, dict[str, Summary]]

    def has(self, row: str) -> bool:
        """Whether ``row`` has a finished run (rows a cut grid leaves out have none)."""
        return row in self.seeds

    def summary(self, row: str, metric: str) -> Summary:
        return self.summ.get(row, {}).get(metric, _EMPTY)

    def compare(self, base_row: str, row: str, metric: str) -> Difference:
        """``row - base_row``: paired over the seeds both rows finished, else Welch's."""
        a = self.seeds.get(base_row, {}).get(metric, {})
        b = self.seeds.get(row, {}).get(metric, {})
        if set(a) & set(b):
            return paired_difference(a, b)
        return difference(self.summary(base_row, metric), self.summary(row, metric))


def row_runs(results: Mapping[str, Mapping[str, Any]]) -> RowRuns:
    """:class:`RowRuns` of the stage-2 results (``results.json``'s ``depth``; failed runs,
    those without ``metrics``, left out)."""
    seeds: dict[str, dict[str, dict[int, float]]] = {}
    for r in results.values():
        if "metrics" not in r:
            continue
        per_metric = seeds.setdefault(r["row"], {})
        for m in METRICS:
            v = r["metrics"].get(m, math.nan)
            if v is not None and math.isfinite(float(v)):
                per_metric.setdefault(m, {})[int(r.get("seed", 0))] = float(v)
    summ = {row: {m: summarize(list(ms.get(m, {}).values())) for m in METRICS}
            for row, ms in seeds.items()}
    return RowRuns(seeds, summ)


def cell_verdict(d: Difference, short: bool = False) -> str:
    """``holds`` / ``reversed`` / ``within noise (MDE x)`` (``noise (MDE x)`` when short)."""
    text = verdict(d)
    return text.replace(f"{NOISE} (", "noise (", 1) if short else text


# --------------------------------------------------------------------------------------------
# every comparison the page judges
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Comparison:
    """One judged change: ``what`` (the row label, e.g. ``+ll+rr`` or ``X=2``), the metric,
    where (backbone · view source) and the paired difference against the r-only row."""

    section: str  # "views" (Table 5 rows) or "rescale" (rescale-X rows) or "convergence"
    what: str
    metric: str
    backbone: str
    source: str
    diff: Difference

    @property
    def kind(self) -> str:
        return verdict_kind(self.diff)

    def text(self) -> str:
        where = f"{self.backbone} · {self.source}" if self.source else self.backbone
        extra = f", {mde_text(self.diff)}" if self.kind == NOISE else ""
        return f"{where} {paper.pct(self.diff.relative)}{extra}"


def trend_comparisons(runs: RowRuns, backbones: Sequence[str], rows: Rows, section: str,
                      metrics: Sequence[str] = EPE) -> list[Comparison]:
    """Each added-views row against the r-only row, per view source, backbone and metric
    (rows with no finished run, e.g. those a cut grid leaves out, are not compared)."""
    out = []
    base_views = rows[0][1]
    for label, views in rows[1:]:
        for m in metrics:
            for src in ("oracle", "generated"):
                for bb in backbones:
                    if not runs.has(row := job_for(bb, src, views).row):
                        continue
                    d = runs.compare(job_for(bb, src, base_views).row, row, m)
                    out.append(Comparison(section, label.split(" (")[0], m, bb, src, d))
    return out


def convergence_comparisons(runs: RowRuns, backbones: Sequence[str], long_steps: int,
                            metric: str = "epe_all") -> list[Comparison]:
    """Per backbone: the r-only row trained for ``long_steps`` against the same seeds at the
    tables' steps (lower = the shorter runs had not converged)."""
    if not long_steps:
        return []
    return [Comparison("convergence", f"r-only at {long_steps} steps", metric, bb, "",
                       runs.compare(job_for(bb, "oracle", ("r",)).row,
                                    job_for(bb, "oracle", ("r",), steps=long_steps).row, metric))
            for bb in backbones]


def all_comparisons(runs: RowRuns, backbones: Sequence[str], x_backbone: str,
                    long_steps: int) -> list[Comparison]:
    return (trend_comparisons(runs, backbones, ABLATION_ROWS, "views")
            + trend_comparisons(runs, [x_backbone], RESCALE_ROWS, "rescale")
            + convergence_comparisons(runs, backbones, long_steps))


_KIND_TITLES = ((HOLDS, "**Holds** (lower beyond the noise)"),
                (NOISE, "**Within noise** (the minimum detectable effect at 80 % power beside "
                        "each: a change that large could hide in it)"),
                (REVERSED, "**Reversed** (higher beyond the noise)"))
_SECTION_WORDS = {"views": "views added (Table 5)", "rescale": "views at s = 1/X (rescale X)",
                  "convergence": "longer r-only training"}


def summary_lines(comparisons: Sequence[Comparison], metrics: Sequence[str] = EPE) -> list[str]:
    """Markdown: per verdict (holds, within noise, reversed), one bullet per (section, row,
    metric) naming each backbone · view source with its change (and MDE within noise)."""
    out: list[str] = []
    for kind, title in _KIND_TITLES:
        groups: dict[tuple[str, str, str], list[str]] = {}
        for c in comparisons:
            if c.kind == kind and c.metric in metrics:
                groups.setdefault((c.section, c.what, c.metric), []).append(c.text())
        out.append(f"{title}:" if groups else f"{title}: none.")
        out += [f"- {_SECTION_WORDS[s]}, {what}, {HEADERS[m]}: {'; '.join(items)}"
                for (s, what, m), items in groups.items()]
        out.append("")
    untested = sum(c.kind not in (HOLDS, NOISE, REVERSED) for c in comparisons
                   if c.metric in metrics)
    if untested:
        out += [f"{untested} comparison(s) not judged (n < 2 or not measured).", ""]
    return out


def readme_summary(numbers: Mapping[str, Any], metrics: Sequence[str] = ("epe_all",)) -> str:
    """The README's results summary from ``results.json`` (``numbers``): what holds, what is
    within noise (with its MDE) and what reversed, EPE All by default."""
    cfg = numbers.get("config", {})
    backbones = list(cfg.get("backbones", []))
    x_backbone = cfg.get("rescale_backbone") or (backbones[0] if backbones else "")
    steps, factor = int(cfg.get("train_steps", 0)), int(cfg.get("convergence_factor", 0))
    long_steps = factor * steps if factor > 1 else 0
    runs = row_runs(numbers.get("depth", {}))
    seeds = cfg.get("train_seeds", [])
    comps = all_comparisons(runs, backbones, x_backbone, long_steps)
    head = (f"Stage 2 at small scale ({', '.join(backbones)}; {len(seeds)} seeds, differences "
            "paired per seed, paired t 95 % interval; two-sided alpha 0.05, power 0.8 for the "
            f"MDE), {', '.join(HEADERS[m] for m in metrics)}, change against r only:")
    return "\n".join([head, "", *summary_lines(comps, metrics)]).rstrip() + "\n"


__all__ = ["Comparison", "RowRuns", "all_comparisons", "cell_verdict",
           "convergence_comparisons", "readme_summary", "row_runs", "summary_lines",
           "trend_comparisons"]
