"""The event study (`s2hwm events`): do the sparse context's gates mark the task's events?

Steps, each a function that the command (s2hwm/cli/events_cmd.py) and tests reuse:
1. `collect_episodes`: episodes of the env's scripted expert (`oracle_action()`, the
   `training.prefill` protocol) with probability-`eps` uniform random actions, as replay rows
   (docs/architecture.md, Data conventions: row t holds obs_t, the action chosen at obs_t, the
   reward received on arriving at obs_t, is_first, is_terminal) plus the post-hoc phase label of
   every step (`info["phase"]`).
2. `train_world_model`: the world model alone (`WorldModel.loss` + Adam with the config's lr,
   eps and grad clip; no policy) on windows [B, T] drawn uniformly from the concatenated
   training episodes (is_first resets the state inside a window). `torch.manual_seed(seed)`
   and a NumPy generator seeded with `seed` make a seed reproduce (on one thread).
3. `episode_gates`: the posterior gates g [L, M] of held-out episodes (eval mode: no gate
   noise), one sequence per episode from its start.
4. `evaluate_gates`: rates, and recall / precision next to their chance levels
   (`s2hwm.analysis.alignment`) for three kinds of boundary at steps >= 1: accepted manager
   boundaries and ETM boundaries (`s2hwm.events.acceptance` with the config's events section)
   and raw gate events (steps with any open gate).
5. `train_etm` and `analysis.event_prediction.errors_from_episodes`: an ETM (the method's
   `etm` config) trained on the frozen world model's posteriors of the training episodes, then
   the k-event prediction error (k = 1..K) of chained ETM steps against the world model's prior
   rolled open-loop under the recorded actions over the same steps, on the held-out episodes.

Seeds: seed s builds the env with seed s, resets training episode i with seed 10_000 s + i and
held-out episode i with 10_000 s + 5_000 + i, and draws the random actions and training
windows from generators seeded with s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from s2hwm.analysis.alignment import boundary_alignment, boundary_precision, transition_alignment
from s2hwm.events.etm import build_etm
from s2hwm.nets.layers import eval_mode

KEYS = ("obs", "action", "reward", "is_first", "is_terminal")
HELD_OUT_OFFSET = 5_000  # reset seeds of held-out episodes: 10_000 seed + 5_000 + i
MAX_EPISODE_STEPS = 100_000  # a guard against envs that never end


@dataclass
class StudySettings:
    """What one seed of the study does (defaults: `s2hwm events`, docs/cli/events.md)."""

    episodes: int = 200  # training episodes
    eval_episodes: int = 20  # held-out episodes
    updates: int = 2000  # world-model updates
    eps: float = 0.2  # probability of a uniform random action instead of the oracle's
    batch_size: int = 8
    batch_length: int = 16
    window: int = 2  # +/- steps around a phase change
    etm_updates: int | None = None  # ETM updates on the trained world model (None: `updates`)
    events_ahead: int = 5  # K of the k-event prediction errors

    def check(self) -> None:
        for name in ("episodes", "eval_episodes", "batch_size", "batch_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} {getattr(self, name)} < 1; allowed: >= 1")
        if self.updates < 0:
            raise ValueError(f"updates {self.updates} < 0; allowed: >= 0")
        if not 0.0 <= self.eps <= 1.0:
            raise ValueError(f"eps {self.eps} outside [0, 1]")
        if self.window < 0:
            raise ValueError(f"window {self.window} < 0; allowed: >= 0")
        if self.etm_updates is not None and self.etm_updates < 0:
            raise ValueError(f"etm_updates {self.etm_updates} < 0; allowed: >= 0")
        if self.events_ahead < 2:
            raise ValueError(f"events_ahead {self.events_ahead} < 2; allowed: >= 2")


# ---- 1. data ----------------------------------------------------------------------------------
def oracle_of(env: gym.Env, name: str = "") -> Callable[[], Any]:
    """The env's (or a wrapper's) `oracle_action` method; ValueError naming the env without."""
    try:
        fn = env.get_wrapper_attr("oracle_action")
    except AttributeError:
        fn = None
    if not callable(fn):
        label = name or type(env.unwrapped).__name__
        raise ValueError(
            f"env {label!r} has no oracle_action() method; the event study needs a scripted "
            "expert (the training.prefill protocol: PegTransfer, the toy tasks, or a user env "
            "that defines it)"
        )
    return fn


def collect_episodes(
    env: gym.Env, episodes: int, eps: float, rng: np.random.Generator, reset_seed: int
) -> list[dict[str, np.ndarray]]:
    """`episodes` oracle episodes with eps-random actions; episode i is reset with seed
    reset_seed + i. -> dicts of per-step arrays [L, ...]: obs, action, reward, is_first,
    is_terminal, phase (labels as str; "" where info has no "phase")."""
    from s2hwm.training.prefill import RandomPolicy

    oracle = oracle_of(env)
    random_policy = RandomPolicy(env.action_space, 1, rng)
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    out = []
    for i in range(episodes):
        obs, info = env.reset(seed=reset_seed + i)
        rows: dict[str, list] = {"obs": [obs], "reward": [0.0], "is_terminal": [False]}
        rows["phase"] = [str(info.get("phase", ""))]
        actions = []
        for _ in range(MAX_EPISODE_STEPS):
            a = random_policy(None, None)[0] if rng.random() < eps else oracle()
            a = int(a) if discrete else np.asarray(a, np.float32)
            actions.append(a)
            obs, r, term, trunc, info = env.step(a)
            rows["obs"].append(obs)
            rows["reward"].append(float(r))
            rows["is_terminal"].append(bool(term))
            rows["phase"].append(str(info.get("phase", "")))
            if term or trunc:
                break
        actions.append(0 if discrete else np.zeros_like(actions[-1]))  # none chosen at the end
        ep = {k: np.asarray(v) for k, v in rows.items()}
        ep["obs"] = np.asarray(rows["obs"], env.observation_space.dtype)
        ep["reward"] = ep["reward"].astype(np.float32)
        ep["action"] = np.asarray(actions, np.int64 if discrete else np.float32)
        ep["is_first"] = np.zeros(len(actions), bool)
        ep["is_first"][0] = True
        out.append(ep)
    return out


def sample_batch(
    stream: dict[str, np.ndarray],
    batch_size: int,
    length: int,
    rng: np.random.Generator,
    keys: Sequence[str] = KEYS,
) -> dict[str, torch.Tensor]:
    """Windows [B, T] of `keys` drawn uniformly from concatenated episodes (`concat_episodes`)."""
    n = len(stream["action"])
    if n < length:
        raise ValueError(
            f"{n} training steps are fewer than the batch length {length}; collect more "
            "episodes or shorten the windows"
        )
    start = rng.integers(0, n - length + 1, size=batch_size)
    idx = start[:, None] + np.arange(length)[None]
    return {k: torch.as_tensor(stream[k][idx]) for k in keys}


def concat_episodes(episodes: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([ep[k] for ep in episodes]) for k in KEYS}


# ---- 2. training ------------------------------------------------------------------------------
def train_world_model(
    wm: torch.nn.Module,
    wm_cfg,
    episodes: Sequence[dict[str, np.ndarray]],
    updates: int,
    batch_size: int,
    batch_length: int,
    rng: np.random.Generator,
    progress: Callable[[int], Any] | None = None,
) -> dict[str, float]:
    """`updates` Adam steps on `wm.loss` (the caller seeds torch). -> the last update's metrics
    (loss, kl, gate_open, gate_any, and the training-mode change_rate and lambda_sparse, which
    show gates opened only by the gate noise), as floats."""
    stream = concat_episodes(episodes)
    device = next(wm.parameters()).device
    opt = torch.optim.Adam(wm.parameters(), lr=wm_cfg.lr, eps=wm_cfg.eps)
    wm.train()
    last: dict[str, float] = {}
    for _ in range(updates):
        batch = sample_batch(stream, batch_size, batch_length, rng)
        _, _, metrics, loss = wm.loss({k: v.to(device) for k, v in batch.items()})
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), wm_cfg.grad_clip)
        opt.step()
        if progress is not None:
            progress(1)
        last = {"loss": float(loss.detach())}
        for k in ("wm/kl", "wm/gate_open", "wm/gate_any", "wm/change_rate", "wm/lambda_sparse"):
            if k in metrics:
                last[k.removeprefix("wm/")] = float(metrics[k])
    return last


# ---- 3. gates ---------------------------------------------------------------------------------
@torch.no_grad()
def episode_gates(wm: torch.nn.Module, episodes: Sequence[dict[str, np.ndarray]]) -> list:
    """Posterior gates of each episode (eval mode, one sequence from its start) -> [L, M] each."""
    device = next(wm.parameters()).device
    out = []
    with eval_mode(wm):
        for ep in episodes:
            batch = {k: torch.as_tensor(ep[k])[None].to(device) for k in KEYS}
            post, *_ = wm.loss(batch)
            if "gate" not in post:
                raise ValueError("the world model has no sparse context (world_model.context)")
            out.append(post["gate"][0].float().cpu().numpy())
    return out


@torch.no_grad()
def episode_posteriors(wm: torch.nn.Module, episodes: Sequence[dict[str, np.ndarray]]) -> list:
    """Posterior states of each episode, the mode of every latent (no sampling), eval mode,
    one sequence from its start -> dicts of CPU tensors [L, ...] (the RSSM state keys)."""
    device = next(wm.parameters()).device
    out = []
    with eval_mode(wm):
        for ep in episodes:
            obs = torch.as_tensor(ep["obs"])[:, None].to(device)  # time-major [L, 1, ...]
            is_first = torch.as_tensor(ep["is_first"])[:, None].to(device)
            prev = wm.prev_actions(torch.as_tensor(ep["action"])[:, None].to(device), is_first)
            post, _ = wm.rssm.observe(wm.embed(obs), prev, is_first, sample=False)
            out.append({k: v[:, 0].float().cpu() for k, v in post.items()})
    return out


# ---- 4. measures ------------------------------------------------------------------------------
def boundary_masks(gates: np.ndarray, events_cfg) -> dict[str, np.ndarray]:
    """One episode's gates [L, M] (step 0 its start) -> boolean masks [L]: "manager" and "etm"
    (accepted boundaries, events.acceptance with `events_cfg`) and "gate" (any open gate)."""
    from s2hwm.events.acceptance import accept_etm, accept_manager, event_evidence

    g = torch.as_tensor(np.asarray(gates, np.float32))[None]
    first = torch.zeros(1, g.shape[1], dtype=torch.bool)
    first[0, 0] = True
    c = events_cfg
    manager = accept_manager(
        g, first, c.manager_min_gap, c.manager_max_gap, c.manager_threshold, c.fixed_k
    )
    etm = accept_etm(g, first, c.etm_threshold, c.etm_max_len)
    gate = event_evidence(g) > 0
    return {"manager": manager[0].numpy(), "etm": etm[0].numpy(), "gate": gate[0].numpy()}


KINDS = ("manager", "etm", "gate")


def evaluate_gates(
    gates: Sequence[np.ndarray], phases: Sequence[Sequence], events_cfg, window: int = 2
) -> dict[str, Any]:
    """Measures of one seed over its held-out episodes (gates [L, M], phases [L] each).

    Rates are over steps >= 1 of all episodes: context_change_rate (any open gate), gate_open
    (mean of g over dimensions), manager_rate, etm_rate (accepted boundaries). For each kind of
    boundary ("manager", "etm", "gate"): recall, recall_chance, changes, precision,
    precision_chance, boundaries, and per-transition recall ("transitions").
    """
    if len(gates) != len(phases):
        raise ValueError(f"{len(gates)} gate sequences for {len(phases)} phase sequences")
    masks = [boundary_masks(g, events_cfg) for g in gates]
    later = [np.asarray(g)[1:] for g in gates]
    steps = int(sum(len(g) for g in later))
    out: dict[str, Any] = {"episodes": len(gates), "steps": steps}

    def rate(values: list[np.ndarray]) -> float:
        return float(np.concatenate(values).mean()) if steps else float("nan")

    out["context_change_rate"] = rate([m["gate"][1:] for m in masks])
    out["gate_open"] = rate([(g > 0.5).mean(-1) for g in later])
    out["manager_rate"] = rate([m["manager"][1:] for m in masks])
    out["etm_rate"] = rate([m["etm"][1:] for m in masks])
    for kind in KINDS:
        pairs = [(p, m[kind]) for p, m in zip(phases, masks)]
        rec = boundary_alignment(pairs, window)
        prec = boundary_precision(pairs, window)
        out[kind] = {
            "recall": rec.hit,
            "recall_chance": rec.chance,
            "changes": rec.changes,
            "precision": prec.precision,
            "precision_chance": prec.chance,
            "boundaries": prec.boundaries,
            "transitions": {
                k: {"recall": a.hit, "chance": a.chance, "changes": a.changes}
                for k, a in transition_alignment(pairs, window).items()
            },
        }
    out["phase_changes"] = out["manager"]["changes"]
    return out


SCALARS = ("context_change_rate", "gate_open", "manager_rate", "etm_rate")
PAIRED = ("recall", "recall_chance", "precision", "precision_chance")


def _nanmean(values: list[float]) -> float:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


def mean_over_seeds(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Means over seeds (nan entries, e.g. precision without boundaries, left out)."""
    mean: dict[str, Any] = {k: _nanmean([r[k] for r in rows]) for k in SCALARS}
    for kind in KINDS:
        mean[kind] = {k: _nanmean([r[kind][k] for r in rows]) for k in PAIRED}
        keys = []
        for r in rows:
            keys += [k for k in r[kind]["transitions"] if k not in keys]
        mean[kind]["transitions"] = {
            k: {
                "recall": _nanmean([r[kind]["transitions"].get(k, {}).get("recall") for r in rows]),
                "chance": _nanmean([r[kind]["transitions"].get(k, {}).get("chance") for r in rows]),
            }
            for k in keys
        }
    preds = [r["event_prediction"] for r in rows if "ratio_k2plus" in r.get("event_prediction", {})]
    if preds:
        mean["event_prediction"] = {
            k: _nanmean([p[k] for p in preds]) for k in ("ratio_k2plus", "ratio_mse_k2plus")
        }
        mean["event_prediction"]["seeds"] = len(preds)
    return mean


def headline(mean: dict[str, Any]) -> dict[str, float]:
    """The command's last stdout line: event_rate (the context-change rate) and the manager
    boundaries' recall / precision with their chance levels, means over seeds."""
    m = mean["manager"]
    return {
        "event_rate": mean["context_change_rate"],
        "manager_rate": mean["manager_rate"],
        "recall": m["recall"],
        "recall_chance": m["recall_chance"],
        "precision": m["precision"],
        "precision_chance": m["precision_chance"],
        "gate_recall": mean["gate"]["recall"],
        "gate_recall_chance": mean["gate"]["recall_chance"],
        "gate_precision": mean["gate"]["precision"],
        "gate_precision_chance": mean["gate"]["precision_chance"],
        "etm_rssm_ratio_k2plus": mean.get("event_prediction", {}).get("ratio_k2plus", math.nan),
    }


def jsonable(x: Any) -> Any:
    """nan -> None (JSON has no NaN), rounded floats, recursively."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, float | np.floating):
        return None if math.isnan(float(x)) else round(float(x), 4)
    if isinstance(x, np.integer):
        return int(x)
    return x


# ---- output -----------------------------------------------------------------------------------
def _f(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _pct(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def to_markdown(rows: Sequence[dict[str, Any]], mean: dict[str, Any], window: int = 2) -> str:
    """Per-seed and mean table of the rates and manager / gate-event recall and precision (each
    with its chance level), then per-transition recall of the manager boundaries."""
    lines = [
        f"Held-out episodes; rates over steps >= 1. Recall: phase changes with a boundary within "
        f"+/-{window} steps; precision: boundaries within +/-{window} of a phase change; chance: "
        "the same numbers of boundaries placed at random (s2hwm.analysis.alignment).",
        "",
        "| seed | context change | gate open | manager | ETM | manager recall (chance) | "
        "manager precision (chance) | gate recall (chance) | gate precision (chance) | "
        "phase changes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def row(label: str, r: dict[str, Any], changes: str) -> str:
        m, g = r["manager"], r["gate"]
        return (
            f"| {label} | {_pct(r['context_change_rate'])} | {_pct(r['gate_open'])} | "
            f"{_pct(r['manager_rate'])} | {_pct(r['etm_rate'])} | "
            f"{_f(m['recall'])} ({_f(m['recall_chance'])}) | "
            f"{_f(m['precision'])} ({_f(m['precision_chance'])}) | "
            f"{_f(g['recall'])} ({_f(g['recall_chance'])}) | "
            f"{_f(g['precision'])} ({_f(g['precision_chance'])}) | {changes} |"
        )

    for r in rows:
        lines.append(row(str(r["seed"]), r, str(r["phase_changes"])))
    lines.append(row("**mean**", mean, f"{sum(r['phase_changes'] for r in rows)} (total)"))
    keys = [k for k in mean["manager"]["transitions"] if k.startswith("-> ")]
    keys += [k for k in mean["manager"]["transitions"] if not k.startswith("-> ")]
    if keys:
        lines += [
            "",
            "Manager-boundary recall (chance) per phase transition ('-> b': into b from any "
            "phase; 'a -> b': from a to b):",
            "",
            "| seed | " + " | ".join(keys) + " |",
            "|---|" + "---|" * len(keys),
        ]
        for r in [*rows, {"seed": "**mean**", **mean}]:
            cells = []
            for k in keys:
                t = r["manager"]["transitions"].get(k)
                if t is None:
                    cells.append("-")
                else:
                    n = f", n={t['changes']}" if "changes" in t else ""
                    cells.append(f"{_f(t['recall'])} ({_f(t['chance'])}{n})")
            lines.append(f"| {r['seed']} | " + " | ".join(cells) + " |")
    lines += event_prediction_markdown(rows, mean)
    lines += bootstrap_markdown(rows)
    return "\n".join(lines) + "\n"


def bootstrap_markdown(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The bootstrap-vs-return table (rows with a "bootstrap" entry, i.e. `--run`), else []."""
    rows = [r for r in rows if "bootstrap" in r]
    if not rows:
        return []
    lines = [
        "",
        "Manager bootstraps at every step of the agent's own train-mode episodes against the "
        "discounted Monte-Carlo return of the extrinsic reward from that step: Pearson "
        "correlation, mean absolute error (bias).",
        "",
        "| run (seed) | B_short | B_event | B_M | mean return | steps | episodes (time-limited) |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        b = r["bootstrap"]
        cells = []
        for name in ("b_short", "b_event", "b_m"):
            a = b.get(name)
            cells.append(
                "-" if a is None else f"r={_f(a['corr'])}, {_f(a['mae'])} ({_f(a['bias'])})"
            )
        lines.append(
            f"| {i} ({r['seed']}) | "
            + " | ".join(cells)
            + f" | {_f(b['return_mean'])} | {b['steps']} | {b['episodes']} ({b['truncated']}) |"
        )
    return lines


def event_prediction_markdown(rows: Sequence[dict[str, Any]], mean: dict[str, Any]) -> list[str]:
    """The k-event prediction table (rows with an "event_prediction" summary), else []."""
    preds = [(r["seed"], r["event_prediction"]) for r in rows if "event_prediction" in r]
    if not preds:
        return []
    K = max(len(p.get("etm_norm", [])) for _, p in preds) or 1
    ks = range(2, K + 1)
    lines = [
        "",
        "k-event prediction from accepted ETM boundaries: chained ETM steps vs the world "
        "model's prior rolled open-loop under the recorded actions to the same boundary; each "
        "model's MSE over its own one-event MSE (as `s2hwm report` draws it), ETM/RSSM ratio "
        "per k; 'k>=2': ratio of the normalised errors pooled over k >= 2 (raw-MSE ratio in "
        "brackets); n: starting boundaries.",
        "",
        "| seed | " + " | ".join(f"k={k} ETM / RSSM" for k in ks) + " | k>=2 ratio | n |",
        "|---|" + "---|" * (len(ks) + 2),
    ]
    for seed, p in preds:
        if "error" in p:
            lines.append(f"| {seed} | {p['error']} |")
            continue
        cells = [f"{_f(p['etm_norm'][k - 1])} / {_f(p['rssm_norm'][k - 1])}" for k in ks]
        ratio = f"{_f(p['ratio_k2plus'])} ({_f(p['ratio_mse_k2plus'])})"
        lines.append(f"| {seed} | " + " | ".join(cells) + f" | {ratio} | {p['count'][0]} |")
    m = mean.get("event_prediction")
    if m:
        ratio = f"{_f(m['ratio_k2plus'])} ({_f(m['ratio_mse_k2plus'])})"
        lines.append("| **mean** | " + " | ".join("" for _ in ks) + f" | {ratio} | |")
    return lines


def plot_episodes(
    episodes: Sequence[dict[str, Any]], path: str | Path, title: str = "", events_cfg=None
) -> Path:
    """PNG of a few episodes, two rows each: phase index over time with the accepted manager
    (dashed) and ETM (dotted) boundaries, and the gate heatmap [M, L]. episodes: dicts with
    "phase" [L], "gate" [L, M] and optionally "manager", "etm" masks [L]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from s2hwm.analysis.episodes import phase_order

    n = max(1, len(episodes))
    fig, axes = plt.subplots(
        2 * n,
        1,
        figsize=(10, 2.6 * n + 0.6),
        gridspec_kw={"height_ratios": [1.0, 1.4] * n},
        squeeze=False,
    )
    axes = axes[:, 0]
    labels: list[str] = []
    for ep in episodes:
        labels += [p for p in phase_order(list(ep["phase"])) if p not in labels]
    for i, ep in enumerate(episodes):
        ax_p, ax_g = axes[2 * i], axes[2 * i + 1]
        phases = list(ep["phase"])
        gate = np.asarray(ep["gate"], np.float32)
        steps = np.arange(len(phases))
        ax_p.step(steps, [labels.index(p) for p in phases], where="post", color="k", lw=1.2)
        ax_p.set_yticks(range(len(labels)))
        ax_p.set_yticklabels(labels, fontsize=6)
        ax_p.set_xlim(-0.5, len(phases) - 0.5)
        ax_p.set_ylabel(f"ep {i}", fontsize=8)
        for t in np.flatnonzero(ep.get("manager", np.zeros(0, bool))):
            ax_p.axvline(t, color="tab:red", ls="--", lw=1.0)
        for t in np.flatnonzero(ep.get("etm", np.zeros(0, bool))):
            ax_p.axvline(t, color="tab:blue", ls=":", lw=1.0)
        ax_g.imshow(
            gate.T,
            aspect="auto",
            cmap="Greys",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            extent=(-0.5, len(phases) - 0.5, gate.shape[1] - 0.5, -0.5),
        )
        ax_g.set_ylabel("gate", fontsize=8)
        ax_g.tick_params(labelsize=6)
    axes[0].set_title(
        (title + "\n" if title else "")
        + "phase (black), manager boundaries (red dashed), ETM boundaries (blue dotted)",
        fontsize=8,
    )
    axes[-1].set_xlabel("step")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ---- 5. event prediction ----------------------------------------------------------------------
def train_etm(
    etm: torch.nn.Module,
    posts: Sequence[dict[str, torch.Tensor]],
    episodes: Sequence[dict[str, np.ndarray]],
    events_cfg,
    updates: int,
    batch_size: int,
    length: int,
    rng: np.random.Generator,
    progress: Callable[[int], Any] | None = None,
) -> dict[str, float]:
    """`updates` steps of `ETM.train_step` on windows [B, length] of the training episodes'
    posteriors (`episode_posteriors`, frozen world model) -> the last step's metrics."""
    keys = ("stoch", "logits", "context", "gate")
    stream = concat_episodes(episodes)
    for k in keys:
        stream[k] = torch.cat([p[k] for p in posts]).numpy()
    device = next(etm.parameters()).device
    etm.train()
    last: dict[str, float] = {}
    for _ in range(updates):
        win = sample_batch(stream, batch_size, length, rng, keys=KEYS + keys)
        win = {k: v.to(device) for k, v in win.items()}
        last = etm.train_step({k: win[k] for k in keys}, win, events_cfg)
        if progress is not None:
            progress(1)
    return last


def event_prediction(
    wm: torch.nn.Module,
    etm: torch.nn.Module,
    held: Sequence[dict[str, np.ndarray]],
    cfg,
    events_ahead: int,
) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]:
    """k-event errors of the ETM and the open-loop prior on held-out episodes -> (the
    `event_prediction.compare` summary, the raw ETM and RSSM errors [N, K])."""
    from s2hwm.analysis.event_prediction import NotAvailable, compare, errors_from_episodes

    posts = episode_posteriors(wm, held)
    actions = [wm.action_input(torch.as_tensor(ep["action"])) for ep in held]
    try:
        with eval_mode(wm, etm):
            errs = errors_from_episodes(wm, etm, posts, actions, cfg.events, events_ahead)
        return compare(*errs), errs
    except NotAvailable as exc:
        return {"error": str(exc)}, (np.zeros((0, events_ahead)), np.zeros((0, events_ahead)))


# ---- one seed ---------------------------------------------------------------------------------
def study_seed(
    cfg,
    seed: int,
    settings: StudySettings,
    wm: torch.nn.Module | None = None,
    progress: Callable[[int], Any] | None = None,
    etm: torch.nn.Module | None = None,
    agent: Any = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One seed: collect, train a fresh context world model (or use `wm`, e.g. an agent's, and
    skip collecting training episodes and training), evaluate on held-out episodes; then, where
    the method has an ETM, train one on the frozen world model (or use `etm`, the agent's) and
    measure its k-event error against the open-loop prior.
    -> (measures, held-out episodes with "phase", "gate", "manager", "etm" for plots). The
    measures hold the raw errors [N, K] under "event_prediction_errors" (`write_outputs` saves
    them); "event_prediction" is their `event_prediction.compare` summary. With `agent` (a
    trained hierarchical agent, whose `wm` and `etm` these are), "bootstrap" compares its
    manager bootstraps with Monte-Carlo returns (`event_prediction.bootstrap_vs_returns`)."""
    from s2hwm import config as config_lib
    from s2hwm.training.envs import make_env
    from s2hwm.world_model.world_model import WorldModel

    settings.check()
    env_cfg = config_lib.to_dict(cfg)["env"]
    env = make_env(env_cfg, seed, randomize=False)
    try:
        oracle_of(env, env_cfg["name"])
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        last: dict[str, float] = {}
        train_eps: list[dict[str, np.ndarray]] = []
        if wm is None:
            train_eps = collect_episodes(env, settings.episodes, settings.eps, rng, 10_000 * seed)
        held = collect_episodes(
            env, settings.eval_episodes, settings.eps, rng, 10_000 * seed + HELD_OUT_OFFSET
        )
        collect_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        if wm is None:
            torch.manual_seed(seed)
            wm = WorldModel(cfg.world_model, env.observation_space, env.action_space)
            wm.to(cfg.train.device)
            last = train_world_model(
                wm,
                cfg.world_model,
                train_eps,
                settings.updates,
                settings.batch_size,
                settings.batch_length,
                rng,
                progress,
            )
        train_s = time.perf_counter() - t1
    finally:
        env.close()
    gates = episode_gates(wm, held)
    phases = [[str(p) for p in ep["phase"]] for ep in held]
    row = {"seed": seed, **evaluate_gates(gates, phases, cfg.events, settings.window)}
    row.update(
        {
            "train_episodes": len(train_eps),
            "train_steps": int(sum(len(ep["action"]) for ep in train_eps)),
            "updates": settings.updates if train_eps else 0,
            "final": last,
            "collect_s": collect_s,
            "train_s": train_s,
        }
    )
    etm_updates = settings.updates if settings.etm_updates is None else settings.etm_updates
    if etm is None and train_eps and etm_updates > 0 and cfg.etm.enabled:
        t2 = time.perf_counter()
        torch.manual_seed(seed)
        etm = build_etm(cfg).to(cfg.train.device)
        steps = sum(len(ep["action"]) for ep in train_eps)
        # Windows long enough for two ETM segments of the longest length, as the data allows.
        length = min(max(settings.batch_length, 2 * cfg.events.etm_max_len), steps)
        posts = episode_posteriors(wm, train_eps)
        row["final"].update(
            train_etm(
                etm,
                posts,
                train_eps,
                cfg.events,
                etm_updates,
                settings.batch_size,
                length,
                rng,
                progress,
            )
        )
        row["etm_updates"], row["etm_train_s"] = etm_updates, time.perf_counter() - t2
    if etm is not None:
        row["event_prediction"], row["event_prediction_errors"] = event_prediction(
            wm, etm, held, cfg, settings.events_ahead
        )
    if agent is not None and hasattr(agent, "bootstrap"):
        from s2hwm.analysis.event_prediction import bootstrap_vs_returns

        def make(i: int):
            return make_env(env_cfg, seed + i, randomize=False)

        row["bootstrap"] = bootstrap_vs_returns(
            agent,
            make,
            settings.eval_episodes,
            10_000 * seed + HELD_OUT_OFFSET,
            cfg.actor_critic.gamma,
        )
    plots = []
    for g, p in zip(gates, phases):
        masks = boundary_masks(g, cfg.events)
        plots.append({"phase": p, "gate": g, "manager": masks["manager"], "etm": masks["etm"]})
    return row, plots


# ---- per-seed results (a killed study resumes) -----------------------------------------------
def _seed_paths(out: Path, seed: int) -> tuple[Path, Path]:
    return out / "seeds" / f"seed{seed}.json", out / "seeds" / f"seed{seed}.npz"


def save_seed(
    out: str | Path, key: dict[str, Any], row: dict[str, Any], plots: Sequence[dict[str, Any]]
) -> None:
    """OUT/seeds/seed<S>.json (the study's `key` and the seed's measures) and .npz (the raw
    k-event errors and the plotted episodes), each written atomically."""
    import io
    import json

    from s2hwm.training.checkpoint import atomic_write_bytes

    js, npz = _seed_paths(Path(out), row["seed"])
    js.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    errors = row.get("event_prediction_errors")
    if errors is not None:
        arrays["etm_error"], arrays["rssm_error"] = errors
    for i, ep in enumerate(plots):
        for name, value in ep.items():
            arrays[f"plot{i}_{name}"] = np.asarray(value)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(npz, buf.getvalue())
    measures = {k: v for k, v in row.items() if k != "event_prediction_errors"}
    text = json.dumps({"key": key, "row": measures}, default=lambda o: o.item())
    atomic_write_bytes(js, text.encode())


def load_seed(
    out: str | Path, seed: int, key: dict[str, Any]
) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
    """A seed saved by `save_seed` under the same `key` -> (row, plots); None when absent.
    ValueError when OUT holds that seed from a different study (another command or config)."""
    import json

    js, npz = _seed_paths(Path(out), seed)
    if not (js.is_file() and npz.is_file()):
        return None
    saved = json.loads(js.read_text())
    if saved["key"] != json.loads(json.dumps(key, default=lambda o: o.item())):
        raise ValueError(
            f"{js} holds seed {seed} of a different study (its config or settings differ); "
            "use another --out, or delete OUT/seeds to start again"
        )
    row = saved["row"]
    plots: dict[int, dict[str, Any]] = {}
    with np.load(npz, allow_pickle=False) as data:
        if "etm_error" in data:
            row["event_prediction_errors"] = (data["etm_error"], data["rssm_error"])
        for name in data.files:
            if name.startswith("plot"):
                i, field = name.removeprefix("plot").split("_", 1)
                value = data[name]
                plots.setdefault(int(i), {})[field] = (
                    [str(x) for x in value] if field == "phase" else value
                )
    return row, [plots[i] for i in sorted(plots)]


def load_run_model(
    run_dir: str | Path, events_overrides: dict[str, Any] | None = None
) -> tuple[Any, Any, dict[str, Any]]:
    """A trained run's config, its agent (with a sparse-context world model) and where it
    came from (`run`,
    `method`, `checkpoint`, `env_steps`), from its latest checkpoint
    (`training.eval_run.load_agent`). `events_overrides` replace entries of the run's events
    section (the acceptance rules). Judge it with
    `study_seed(cfg, cfg.seed, settings, wm=agent.wm, etm=agent.etm, agent=agent)`:
    fresh oracle episodes of the run's env (randomize off) are the held-out set; its replay is
    not used, since replay rows carry no phase labels."""
    from s2hwm import config as config_lib
    from s2hwm.training.eval_run import load_agent

    cfg, agent, data, path = load_agent(run_dir)
    if events_overrides:
        config_lib.apply_overrides(cfg.events, events_overrides, prefix="events.")
    wm = getattr(agent, "wm", None)
    if wm is None or not cfg.world_model.context:
        raise ValueError(f"run {str(run_dir)!r} ({cfg.method}) has no sparse-context world model")
    meta = {
        "run": str(run_dir),
        "method": cfg.method,
        "checkpoint": str(path),
        "env_steps": int(data["counters"]["env_steps"]),
    }
    return cfg, agent, meta


def save_event_prediction(out: Path, errors: Sequence[tuple[int, tuple]], title: str) -> None:
    """DIR/event_prediction.npz (etm_error, rssm_error [N, K] and seed [N], all seeds) and
    DIR/event_prediction.png (`plot_event_prediction` of the pooled rows)."""
    import io

    from s2hwm.analysis.event_prediction import plot_event_prediction
    from s2hwm.training.checkpoint import atomic_write_bytes

    etm = np.concatenate([e[0] for _, e in errors])
    rssm = np.concatenate([e[1] for _, e in errors])
    seed = np.concatenate([np.full(len(e[0]), s) for s, e in errors])
    buf = io.BytesIO()
    np.savez(buf, etm_error=etm, rssm_error=rssm, seed=seed)
    atomic_write_bytes(out / "event_prediction.npz", buf.getvalue())
    plot_event_prediction(etm, rssm, out / "event_prediction.png", f"{title}, all seeds")


def write_outputs(
    out: str | Path,
    rows: Sequence[dict[str, Any]],
    plots: Sequence[Sequence[dict[str, Any]]],
    info: dict[str, Any],
    window: int = 2,
    plot_episodes_per_seed: int = 3,
) -> dict[str, Any]:
    """DIR/summary.json ({**info, seeds: rows, mean}), DIR/events.md (the table, the command
    above it) and DIR/episodes_seed<S>.png (the first held-out episodes of each row). -> the
    summary as written."""
    import json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    errors = [(r["seed"], r.get("event_prediction_errors")) for r in rows]
    rows = [{k: v for k, v in r.items() if k != "event_prediction_errors"} for r in rows]
    errors = [(seed, e) for seed, e in errors if e is not None and len(e[0])]
    if errors:
        save_event_prediction(out, errors, info.get("title", "Event study"))
    mean = mean_over_seeds(rows)
    summary = jsonable({**info, "seeds": list(rows), "mean": mean, "headline": headline(mean)})
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    title = info.get("title", "Event study")
    head = f"# {title}\n\n"
    if info.get("command"):
        head += f"```\n{info['command']}\n```\n\n"
    (out / "events.md").write_text(head + to_markdown(summary["seeds"], summary["mean"], window))
    if plot_episodes_per_seed > 0:
        for i, (row, eps) in enumerate(zip(rows, plots)):
            name = f"episodes_seed{row['seed']}.png" if "run" not in row else f"episodes_run{i}.png"
            plot_episodes(eps[:plot_episodes_per_seed], out / name, f"{title}, seed {row['seed']}")
    return summary
