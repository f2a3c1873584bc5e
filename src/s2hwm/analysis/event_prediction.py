"""Multi-event prediction error (paper Fig. multievent_prediction).

ETM and policy-conditioned RSSM rollouts start from the same posterior stochastic states at event
boundaries and are compared with the posterior stochastic states at the matching future
boundaries tau_{i+k}, k = 1..K. Each model's error is divided by its own one-event MSE (mean
over trajectories at k = 1), so the curves show relative error growth; lower is better.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from s2hwm.analysis.episodes import field  # noqa: E402


class NotAvailable(RuntimeError):
    """The data for an analysis cannot be obtained for a run; the message says why."""


def multi_event_mse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """pred, target: [N, K, S] stochastic states k events ahead -> MSE [N, K] (nan-padded)."""
    return np.mean((np.asarray(pred, float) - np.asarray(target, float)) ** 2, axis=-1)


def normalise(err: np.ndarray) -> np.ndarray:
    """err: [N, K] MSE per trajectory and number of events -> err / mean_n err[:, 0]."""
    err = np.asarray(err, dtype=np.float64)
    one_event = np.nanmean(err[:, 0])
    if not np.isfinite(one_event) or one_event <= 0:
        raise ValueError("one-event MSE must be positive and finite to normalise by it")
    return err / one_event


def summarise(err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised [N, K] errors -> mean [K], trajectory-level std (ddof=1) [K], count [K]."""
    count = np.sum(np.isfinite(err), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # columns with < 2 trajectories
        mean = np.nanmean(err, axis=0)
        std = np.where(count > 1, np.nanstd(err, axis=0, ddof=1), 0.0)
    return mean, std, count


def plot_event_prediction(etm_err: np.ndarray, rssm_err: np.ndarray, path: str | Path) -> Path:
    """Both models' normalised error vs number of future events, mean line and std band."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, err, color in (("ETM", etm_err, "tab:red"), ("RSSM rollout", rssm_err, "tab:blue")):
        mean, std, count = summarise(normalise(err))
        k = np.arange(1, len(mean) + 1)
        ax.plot(k, mean, marker="o", color=color, label=f"{name} (N={int(count[0])})")
        ax.fill_between(k, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("number of future events k")
    ax.set_ylabel("MSE / own one-event MSE")
    ax.set_title("Multi-event stochastic-state prediction error\n(lower is better)", fontsize=10)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    fig.savefig(path.with_suffix(".pdf"))
    plt.close(fig)
    return path


def errors_from_archives(paths: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """ETM and RSSM multi-event errors [N, K] saved in episode-record archives.

    An eval that runs both predictors stores `etm_error` and `rssm_error` [N, K] (one row per
    starting boundary, nan where the episode had fewer than k further boundaries); rows of all
    archives are stacked. Raises NotAvailable when no archive holds them.
    """
    etm, rssm = [], []
    for path in paths:
        with np.load(path, allow_pickle=False) as data:
            e, r = field(dict(data), "etm_error"), field(dict(data), "rssm_error")
        if e is not None and r is not None and e.size and r.size:
            etm.append(e.reshape(-1, e.shape[-1]))
            rssm.append(r.reshape(-1, r.shape[-1]))
    if not etm:
        raise NotAvailable(
            "the episode records hold no ETM/RSSM multi-event errors (etm_error, rssm_error): "
            "the evaluation of this run does not compute them yet"
        )
    return stack_rows(etm), stack_rows(rssm)


def stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    """Concatenate [n_i, K_i] arrays into [sum n_i, max K_i], nan-padded."""
    width = max(r.shape[1] for r in rows)
    padded = [
        np.pad(r.astype(float), ((0, 0), (0, width - r.shape[1])), constant_values=np.nan)
        for r in rows
    ]
    return np.concatenate(padded)
