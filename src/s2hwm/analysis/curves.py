"""Learning curves: success rate and return vs env steps, mean line and std band over seeds.

Paper Fig. (task_performance): "Lines show means, and shaded bands show sample standard
deviations across three training seeds. Gray denotes prefill." Each seed's metric is averaged
in fixed env-step bins (training episodes ending in the bin), carried forward over empty bins,
then seeds are combined per bin.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from s2hwm.analysis.rundirs import Run, metric_series, read_metrics  # noqa: E402
from s2hwm.analysis.stats import METHOD_ORDER, method_label, ordered_methods  # noqa: E402

# (panel title, y label, training-episode key, eval key, scale to display units)
PANELS = (
    ("Success rate", "success rate (%)", "episode/success", "eval/success_rate", 100.0),
    ("Episode return", "episode return (sparse reward)", "episode/return", "eval/return", 1.0),
)
GROUPS = {
    "main": ("ppo", "dreamerv2", "gas_dreamerv3", "s2hwm"),
    "ablations": ("s2hwm", "s2hwm_fixed_k", "s2hwm_no_etm", "s2hwm_flat"),
}


def method_color(method: str) -> str:
    palette = plt.get_cmap("tab10").colors
    idx = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    return matplotlib.colors.to_hex(palette[idx % len(palette)])


def binned(steps: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of `values` per step bin [len(edges) - 1]; empty bins carry the last mean (nan
    before the first datum)."""
    out = np.full(len(edges) - 1, np.nan)
    idx = np.clip(np.searchsorted(edges, steps, side="right") - 1, 0, len(out) - 1)
    for i in range(len(out)):
        sel = values[idx == i]
        if sel.size:
            out[i] = sel.mean()
        elif i > 0:
            out[i] = out[i - 1]
    return out


def step_edges(max_step: int, prefill: int, bins: int) -> np.ndarray:
    """Bin edges over [0, max_step] with the prefill end as one of them, so that no bin mixes
    prefill episodes with the agent's (each bin's mean is drawn at its end)."""
    if 0 < prefill < max_step:
        first = int(np.clip(round(bins * prefill / max_step), 1, bins - 1))
        head = np.linspace(0, prefill, first + 1)
        return np.concatenate([head, np.linspace(prefill, max_step, bins - first + 1)[1:]])
    return np.linspace(0, max_step, bins + 1)


def straddles_prefill(row: dict, prefill: int) -> bool:
    """A training episode that started in the prefill and ended after it: its actions were
    mostly the prefill policy's (the oracle's, at the end of the prefill), so it is neither a
    prefill point (it ends outside the grey region) nor an agent point; it is left out."""
    length = row.get("episode/length")
    return length is not None and row["step"] > prefill and row["step"] - length < prefill


def seed_curves(
    runs: list[Run], train_key: str, eval_key: str, edges: np.ndarray
) -> tuple[np.ndarray, str]:
    """[seeds, bins] curves of one method, from training episodes (or eval points if none)."""
    curves, source = [], "training episodes"
    for run in runs:
        rows = [r for r in read_metrics(run.path) if not straddles_prefill(r, run.prefill)]
        steps, values = metric_series(rows, train_key)
        if steps.size == 0:
            steps, values = metric_series(rows, eval_key)
            source = "deterministic eval"
        if steps.size:
            curves.append(binned(steps, values, edges))
    return np.asarray(curves).reshape(len(curves), len(edges) - 1), source


def band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample std (ddof = 1, 0 where only one seed has data) per bin."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan bins before the first datum
        mean = np.nanmean(curves, axis=0)
        count = np.sum(~np.isnan(curves), axis=0)
        std = np.where(count > 1, np.nanstd(curves, axis=0, ddof=1), 0.0)
    return mean, std


def _env_title(runs: list[Run]) -> str:
    names = {str(r.config.get("env", {}).get("name", "?")) for r in runs}
    if names <= {"peg_transfer"}:
        return "PegTransfer"
    return ", ".join(sorted(names))


def plot_learning_curves(
    runs: list[Run], out_stem: str | Path, methods: list[str] | None = None, bins: int = 40
) -> list[Path]:
    """Two panels (success %, return) vs env steps; writes `<out_stem>.png` and `.pdf`.
    Fewer bins are used when a seed has few episodes (about 5 episodes per bin at least)."""
    by_method: dict[str, list[Run]] = {}
    for run in runs:
        by_method.setdefault(run.method, []).append(run)
    methods = ordered_methods(methods if methods is not None else by_method)
    methods = [m for m in methods if m in by_method]
    if not methods:
        return []
    max_step = max(max(r.steps for r in by_method[m]) for m in methods)
    for m in methods:
        for run in by_method[m]:
            steps, _ = metric_series(read_metrics(run.path), PANELS[0][2])
            max_step = max(max_step, int(steps.max()) if steps.size else 0)
    max_step = max(max_step, 1)
    episodes = min(
        len(metric_series(read_metrics(r.path), "episode/return")[0])
        for m in methods
        for r in by_method[m]
    )
    bins = int(np.clip(episodes // 5, 5, bins))
    prefill = max((r.prefill for m in methods for r in by_method[m]), default=0)
    edges = step_edges(max_step, prefill, bins)
    centres = edges[1:]  # a bin's mean is drawn at its end

    fig, axes = plt.subplots(1, len(PANELS), figsize=(6 * len(PANELS), 4.2))
    for ax, (title, ylabel, train_key, eval_key, scale) in zip(axes, PANELS):
        sources = set()
        for method in methods:
            curves, source = seed_curves(by_method[method], train_key, eval_key, edges)
            if not len(curves):
                continue
            sources.add(source)
            mean, std = band(curves * scale)
            color = method_color(method)
            label = f"{method_label(method)} (n={len(curves)})"
            ax.plot(centres, mean, color=color, label=label, lw=1.8)
            ax.fill_between(centres, mean - std, mean + std, color=color, alpha=0.2, lw=0)
        if prefill > 0:
            label = "prefill" + (" (none for PPO)" if "ppo" in methods else "")
            ax.axvspan(0, prefill, color="0.6", alpha=0.35, lw=0, label=label)
        ax.set_title(f"{title} ({' / '.join(sorted(sources)) or 'no data'})")
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        ax.set_xlim(0, max_step)
        if scale == 100.0:
            ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    shown = [r for m in methods for r in by_method[m]]
    fig.suptitle(
        f"{_env_title(shown)} learning curves: mean over seeds, band = sample std (ddof=1)",
        fontsize=11,
    )
    fig.tight_layout()
    out_stem = Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [out_stem.with_suffix(".png"), out_stem.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return paths


def plot_all_curves(runs: list[Run], out_dir: str | Path) -> dict[str, list[Path]]:
    """`curves_main` (baselines vs S²-HWM) and `curves_ablations`, each when it has data;
    methods outside both groups go to `curves_other`."""
    present = {r.method for r in runs}
    out: dict[str, list[Path]] = {}
    grouped = set()
    for name, group in GROUPS.items():
        members = [m for m in group if m in present]
        grouped.update(members)
        if members and not (name == "ablations" and members == ["s2hwm"]):
            out[name] = plot_learning_curves(runs, Path(out_dir) / f"curves_{name}", members)
    rest = sorted(present - grouped)
    if rest:
        out["other"] = plot_learning_curves(runs, Path(out_dir) / "curves_other", rest)
    return out
