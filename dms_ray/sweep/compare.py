"""Paper-style ablation tables from MLflow runs (the DMS paper's Table 5 layout).

Rows are configurations (view subsets, or rescale factors X), columns are EPE and >3px over
All / Occ / Oof pixels, one block per backbone; the best value of each column within a block is
bold. Runs are read back from the tracking store, so the table always shows what was logged.

A run takes part when it has the params ``backbone`` and ``label`` (the row name, e.g.
``r+ll+rr+c`` or ``X=1.5``) and the final metrics ``epe_all`` … ``px3_oof``. Repeats of one
configuration (other seeds) are averaged and counted.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dms_ray.tracking import TrackingConfig


@dataclass(frozen=True)
class CompareConfig:
    """``jobs/compare.py`` settings: which sweep to tabulate and where the tables go."""

    experiment: str = ""  # MLflow experiment of the sweep
    parent: str | None = None  # parent run id (None: the newest sweep parent; "all": every run)
    output: str = "outputs/compare"
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


METRICS: tuple[str, ...] = ("epe_all", "epe_occ", "epe_oof", "px3_all", "px3_occ", "px3_oof")
HEADERS = {"epe_all": "EPE All", "epe_occ": "EPE Occ", "epe_oof": "EPE Oof",
           "px3_all": ">3px All", "px3_occ": ">3px Occ", "px3_oof": ">3px Oof"}


@dataclass(frozen=True)
class Row:
    backbone: str
    label: str
    n: int
    values: dict[str, float]
    order: float = 0.0  # sort key inside a block (number of views, or X)


def runs_table(experiment: str, tracking_uri: str | None = None, parent_run_id: str | None = None,
               status: str = "FINISHED") -> list[dict]:
    """The experiment's runs as dicts of params and metrics (nested trial runs only when
    ``parent_run_id`` is given)."""
    import mlflow

    from dms_ray.tracking import resolve_uri

    client = mlflow.MlflowClient(resolve_uri(tracking_uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"no MLflow experiment named {experiment!r} in {resolve_uri(tracking_uri)}")
    filters = [f"attributes.status = '{status}'"] if status else []
    if parent_run_id:
        filters.append(f"tags.mlflow.parentRunId = '{parent_run_id}'")
    runs = client.search_runs([exp.experiment_id], " and ".join(filters), max_results=10000)
    return [{"run_id": r.info.run_id, "params": dict(r.data.params), "metrics": dict(r.data.metrics)}
            for r in runs]


def aggregate(runs: Sequence[dict], metrics: Sequence[str] = METRICS) -> list[Row]:
    groups: dict[tuple[str, str], list[dict]] = {}
    order: dict[tuple[str, str], float] = {}
    for r in runs:
        p = r["params"]
        if "backbone" not in p or "label" not in p:
            continue
        key = (p["backbone"], p["label"])
        groups.setdefault(key, []).append(r["metrics"])
        order[key] = float(p.get("order", len(p["label"].split("+"))))
    rows = []
    for key, ms in groups.items():
        vals = {}
        for m in metrics:
            xs = [x[m] for x in ms if m in x and math.isfinite(x[m])]
            vals[m] = float(np.mean(xs)) if xs else float("nan")
        rows.append(Row(key[0], key[1], len(ms), vals, order[key]))
    rows.sort(key=lambda r: (r.backbone, r.order, r.label))
    return rows


def _best(rows: Sequence[Row], metric: str) -> float:
    xs = [r.values[metric] for r in rows if math.isfinite(r.values[metric])]
    return min(xs) if xs else float("nan")


def to_markdown(rows: Sequence[Row], metrics: Sequence[str] = METRICS, title: str = "") -> str:
    out = [f"### {title}", ""] if title else []
    for backbone in sorted({r.backbone for r in rows}):
        block = [r for r in rows if r.backbone == backbone]
        best = {m: _best(block, m) for m in metrics}
        out.append(f"**{backbone}**")
        out.append("")
        out.append("| views | n | " + " | ".join(HEADERS.get(m, m) for m in metrics) + " |")
        out.append("|---|---|" + "---|" * len(metrics))
        for r in block:
            cells = []
            for m in metrics:
                v = r.values[m]
                text = "–" if not math.isfinite(v) else f"{v:.3f}" if m.startswith("epe") else f"{v:.2f}"
                cells.append(f"**{text}**" if math.isfinite(v) and v == best[m] else text)
            out.append(f"| {r.label} | {r.n} | " + " | ".join(cells) + " |")
        out.append("")
    out.append("EPE in px, >3px in % of pixels with ground truth; lower is better; bold = best "
               "in its column for that backbone; n = runs averaged.")
    return "\n".join(out) + "\n"


def to_csv(rows: Sequence[Row], metrics: Sequence[str] = METRICS) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["backbone", "views", "n", *metrics])
    for r in rows:
        w.writerow([r.backbone, r.label, r.n, *(f"{r.values[m]:.6g}" for m in metrics)])
    return buf.getvalue()


EPE_METRICS = ("epe_all", "epe_occ", "epe_oof")


def bar_chart(rows: Sequence[Row], path: str | Path, metrics: Sequence[str] = EPE_METRICS) -> Path:
    """Grouped bars: one panel per backbone, groups = pixel subsets, bars = configurations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    backbones = sorted({r.backbone for r in rows})
    fig, axes = plt.subplots(1, len(backbones), figsize=(4.5 * len(backbones), 3.4), squeeze=False)
    for ax, backbone in zip(axes[0], backbones):
        block = [r for r in rows if r.backbone == backbone]
        x = np.arange(len(metrics))
        width = 0.8 / max(1, len(block))
        for i, r in enumerate(block):
            ax.bar(x + i * width - 0.4 + width / 2, [r.values[m] for m in metrics], width, label=r.label)
        ax.set_xticks(x, [HEADERS.get(m, m) for m in metrics])
        ax.set_title(backbone)
        ax.set_ylabel("px")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def latest_parent(experiment: str, tracking_uri: str | None) -> str | None:
    """The newest run of the experiment tagged as a sweep parent."""
    return next((r["run_id"] for r in runs_table(experiment, tracking_uri, status="")
                 if r["params"].get("sweep.role") == "parent"), None)


def write_comparison(cfg: CompareConfig) -> int:
    """Tables and chart of ``cfg.experiment`` into ``cfg.output`` (a folder or an object-store
    URI: the files are then made locally and uploaded), logged to the parent run; prints the
    table. Exit status 1 when there is nothing to compare."""
    import sys

    from dms_ray.data import storage
    from dms_ray.data.shards import atomic_write_bytes
    from dms_ray.sweep.outputs import written_locally

    if not cfg.experiment:
        print("compare: error: --experiment is required", file=sys.stderr)
        return 2
    uri = cfg.tracking.tracking_uri
    parent = cfg.parent or latest_parent(cfg.experiment, uri)
    parent = None if parent == "all" else parent
    rows = aggregate(runs_table(cfg.experiment, uri, parent_run_id=parent))
    if not rows:
        print(f"no finished runs with 'backbone' and 'label' params in {cfg.experiment!r}", file=sys.stderr)
        return 1
    out = storage.location(cfg.output)
    md = to_markdown(rows, title=f"{cfg.experiment} ablation")
    with written_locally(out) as local:
        atomic_write_bytes(local / "ablation.md", md.encode())
        atomic_write_bytes(local / "ablation.csv", to_csv(rows).encode())
        bar_chart(rows, local / "ablation.png")
        print(md)
        print(f"tables: {storage.join(out, 'ablation.md')}, {storage.join(out, 'ablation.csv')}; "
              f"chart: {storage.join(out, 'ablation.png')}")
        if parent:
            import mlflow

            from dms_ray.tracking import resolve_uri

            client = mlflow.MlflowClient(resolve_uri(uri))
            for f in ("ablation.md", "ablation.csv", "ablation.png"):
                client.log_artifact(parent, str(local / f), "compare")
            print(f"logged to parent run {parent}")
    return 0
