"""Figures of an experiment report, in the spirit of the paper's Figs. 2 to 4 (matplotlib, Agg).

Per-tick values come from the run records (``trajectory.npz``) through
``swarm_common.metrics.series``; nothing here re-implements a metric.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from orchestrator.experiments.report import CellResult  # noqa: E402
from orchestrator.experiments.runner import RunJob, is_finished  # noqa: E402
from orchestrator.experiments.sets import GROUP_AXES, METRICS, MODEL_LABELS, ExperimentCase, ExperimentSet  # noqa: E402
from orchestrator.view.render import draw_world  # noqa: E402
from swarm_common.metrics import MetricParams, Series, series  # noqa: E402
from swarm_common.runrecord import RunRecord, load_run  # noqa: E402
from swarm_common.world import make_world  # noqa: E402

DPI = 80
MODEL_COLORS = {"pf": "tab:blue", "nmpc-centralized": "tab:orange", "nmpc-decentralized": "tab:green"}
BAR_METRICS = ("T", "E_d", "R_d", "E_v", "R_v", "order", "min_agent", "min_obs")


@dataclass(frozen=True)
class ShownRun:
    """The run drawn for one (case, model): its record and its per-tick metric series."""

    job: RunJob
    record: RunRecord
    series: Series
    params: MetricParams


def shown_run(jobs: Sequence[RunJob], case: str, model: str) -> ShownRun | None:
    """The finished run of (case, model) with the lowest seed, with its series recomputed."""
    finished = sorted((j for j in jobs if j.case == case and j.model == model and is_finished(j)),
                      key=lambda j: j.seed)
    if not finished:
        return None
    job = finished[0]
    rec = load_run(job.run_dir)
    params = MetricParams.from_scenario(rec.scenario)
    tr = rec.trajectory
    return ShownRun(job, rec, series(tr.t, tr.pos, tr.vel, rec.obstacles, params), params)


def _color(model: str) -> str:
    return MODEL_COLORS.get(model, "tab:gray")


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_trajectories(cases: Sequence[ExperimentCase], models: Sequence[str], shown: dict[tuple[str, str], ShownRun],
                      path: Path) -> Path:
    """Top views (paper Figs. 2a, 3a/d, 4a/d): one row per model, one column per case."""
    fig, axes = plt.subplots(len(models), len(cases), figsize=(3.4 * len(cases), 3.2 * len(models)),
                             squeeze=False)
    for row, model in enumerate(models):
        for col, case in enumerate(cases):
            ax = axes[row][col]
            run = shown.get((case.name, model))
            if run is None:
                ax.set_axis_off()
                ax.set_title(f"{MODEL_LABELS.get(model, model)}, {case.name}: no run", fontsize=9)
                continue
            draw_world(ax, make_world(run.record.scenario), run.record.trajectory.pos)
            ax.set_title(f"{MODEL_LABELS.get(model, model)}, {case.name} (seed {run.job.seed})", fontsize=9)
            ax.tick_params(labelsize=7)
            ax.xaxis.label.set_size(8)
            ax.yaxis.label.set_size(8)
    handles, labels = next(((h, lab) for ax in axes.ravel() for h, lab in [ax.get_legend_handles_labels()] if h),
                           ([], []))
    if handles:  # one legend for every panel: the marks and the drones' colours
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.06 + 0.03 * (len(labels) > 6), 1, 1))
    else:
        fig.tight_layout()
    return _save(fig, path)


def plot_timeseries(case: ExperimentCase, models: Sequence[str], shown: dict[tuple[str, str], ShownRun], path: Path) -> Path:
    """Paper Fig. 2b-e for one case: distance and speed bands, order, obstacle clearance over time."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    (ax_d, ax_v), (ax_o, ax_c) = axes
    params = None
    for model in models:
        run = shown.get((case.name, model))
        if run is None:
            continue
        s, params, color = run.series, run.params, _color(model)
        label = f"{MODEL_LABELS.get(model, model)} (seed {run.job.seed})"
        ax_d.fill_between(s.t, s.dist_min, s.dist_max, color=color, alpha=0.2, lw=0)
        ax_d.plot(s.t, s.dist_mean, color=color, lw=1.3, label=label)
        ax_v.fill_between(s.t, s.speed_min, s.speed_max, color=color, alpha=0.2, lw=0)
        ax_v.plot(s.t, s.speed_mean, color=color, lw=1.3, label=label)
        ax_o.plot(s.t, s.order, color=color, lw=1.3, label=label)
        clearance = np.where(np.isfinite(s.obstacle_clearance), s.obstacle_clearance, np.nan)
        ax_c.plot(s.t, clearance, color=color, lw=1.3, label=label)
    if params is not None:
        ax_d.axhline(params.d_ref, color="k", ls="--", lw=0.8, label="d_ref")
        ax_v.axhline(params.v_ref, color="k", ls="--", lw=0.8, label="v_ref")
        ax_c.axhline(params.drone_radius, color="0.4", ls=":", lw=0.8, label="drone radius")
        ax_c.axhline(0.0, color="tab:red", ls="-", lw=0.8, label="contact")
    ax_d.set_ylabel("inter-agent distance (m)\nmean, min-max over K nearest")
    ax_v.set_ylabel("speed (m/s)\nmean, min-max over drones")
    ax_o.set_ylabel("Phi_order")
    ax_c.set_ylabel("min clearance to a cylinder (m)")
    for ax in (ax_o, ax_c):
        ax.set_xlabel("t (s)")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    ax_d.legend(fontsize=7, loc="best")
    ax_c.legend(fontsize=7, loc="best")
    fig.suptitle(f"{case.name}: per-tick metrics", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _case_tick(case: ExperimentCase) -> str:
    return f"{case.value:g}" if case.value is not None else case.name


def plot_bars(exp: ExperimentSet, group: str, cases: Sequence[ExperimentCase], cells: Sequence[CellResult],
              path: Path) -> Path:
    """Paper Fig. 3g: mean ± std over seeds of the metrics per case, with the paper's means."""
    titles = {key: title for key, title, _ in METRICS}
    by_key = {(c.case, c.model): c for c in cells}
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5))
    x = np.arange(len(cases))
    width = 0.8 / max(len(exp.models), 1)
    for ax, key in zip(axes.ravel(), BAR_METRICS):
        for k, model in enumerate(exp.models):
            offset = (k - (len(exp.models) - 1) / 2) * width
            aggs = [by_key[(c.name, model)].metrics[key] for c in cases]
            ax.bar(x + offset, [a.mean for a in aggs], width, yerr=[a.std for a in aggs], capsize=2,
                   color=_color(model), label=MODEL_LABELS.get(model, model))
            paper = [exp.paper(c.name, model).get(key) for c in cases]
            means = [p[0] if isinstance(p, tuple) else p if isinstance(p, float) else np.nan for p in paper]
            if np.isfinite(means).any():
                ax.scatter(x + offset, means, marker="D", color="k", s=14, zorder=3, label="paper (mean)")
        ax.set_title(titles[key], fontsize=9)
        ax.set_xticks(x, [_case_tick(c) for c in cases], fontsize=8)
        ax.tick_params(axis="y", labelsize=8)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel(GROUP_AXES.get(group, group), fontsize=8)
    handles, labels = [], []
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return _save(fig, path)


def write_figures(exp: ExperimentSet, cells: Sequence[CellResult], jobs: Sequence[RunJob], out: Path) -> list[Path]:
    """All figures of a report under ``out/figures``: trajectories, time series, bars per group."""
    folder = out / "figures"
    paths: list[Path] = []
    for group, cases in exp.groups().items():
        shown = {(c.name, m): run for c in cases for m in exp.models
                 if (run := shown_run(jobs, c.name, m)) is not None}
        if not shown:
            continue
        paths.append(plot_trajectories(cases, exp.models, shown, folder / f"trajectories-{group}.png"))
        for case in cases:
            paths.append(plot_timeseries(case, exp.models, shown, folder / f"timeseries-{case.name}.png"))
        paths.append(plot_bars(exp, group, cases, cells, folder / f"bars-{group}.png"))
    return paths
