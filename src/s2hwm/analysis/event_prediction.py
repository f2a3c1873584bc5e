"""Multi-event prediction error (paper Fig. multievent_prediction).

ETM and policy-conditioned RSSM rollouts start from the same posterior stochastic states at event
boundaries and are compared with the posterior stochastic states at the matching future
boundaries tau_{i+k}, k = 1..K. Each model's error is divided by its own one-event MSE (mean
over trajectories at k = 1), so the curves show relative error growth; lower is better.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from s2hwm.analysis.episodes import field  # noqa: E402
from s2hwm.training.evaluate import seeded  # noqa: E402
from s2hwm.world_model.losses import discounted_returns  # noqa: E402


class NotAvailable(RuntimeError):
    """The data for an analysis cannot be obtained for a run; the message says why."""


def multi_event_mse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """pred, target: [N, K, S] stochastic states k events ahead -> MSE [N, K] (nan-padded)."""
    return np.mean((np.asarray(pred, float) - np.asarray(target, float)) ** 2, axis=-1)


def normalise(err: np.ndarray) -> np.ndarray:
    """err: [N, K] MSE per trajectory and number of events -> err / mean_n err[:, 0]."""
    err = np.asarray(err, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-nan column
        one_event = np.nanmean(err[:, 0])
    if not np.isfinite(one_event) or one_event <= 0:
        raise ValueError(f"one-event error is {one_event}: nothing to normalise by")
    return err / one_event


def summarise(err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised [N, K] errors -> mean [K], trajectory-level std (ddof=1) [K], count [K]."""
    count = np.sum(np.isfinite(err), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # columns with < 2 trajectories
        mean = np.nanmean(err, axis=0)
        std = np.where(count > 1, np.nanstd(err, axis=0, ddof=1), 0.0)
    return mean, std, count


def quantiles(err: np.ndarray, q=(0.25, 0.5, 0.75)) -> np.ndarray:
    """Normalised [N, K] errors -> quantiles over trajectories [len(q), K] (nan-aware; an error
    is non-negative, so a band of quantiles, unlike mean +/- std, never dips below zero)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan columns
        return np.nanquantile(np.asarray(err, dtype=np.float64), q, axis=0)


def plot_event_prediction(
    etm_err: np.ndarray, rssm_err: np.ndarray, path: str | Path, subtitle: str = ""
) -> Path:
    """Both models' normalised error vs number of future events: median line, 25-75% band."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, err, color in (("ETM", etm_err, "tab:red"), ("RSSM rollout", rssm_err, "tab:blue")):
        norm = normalise(err)
        low, median, high = quantiles(norm)
        count = np.sum(np.isfinite(norm), axis=0)
        k = np.arange(1, len(median) + 1)
        label = f"{name} ({int(count[0])} trajectories)"
        ax.plot(k, median, marker="o", color=color, label=label)
        ax.fill_between(k, low, high, color=color, alpha=0.2, lw=0)
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("number of future events k")
    ax.set_ylabel("MSE / own one-event MSE\n(median, 25-75%)")
    title = "Multi-event stochastic-state prediction error (lower is better)"
    ax.set_title(title + (f"\n{subtitle}" if subtitle else ""), fontsize=10)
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


# ---- extraction from recorded episodes (the event study) -------------------------------------
@torch.no_grad()
def errors_from_episodes(
    wm,
    etm,
    posts: list[dict[str, torch.Tensor]],
    actions: list[torch.Tensor],
    events_cfg,
    max_events: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """ETM and open-loop RSSM errors [N, K] on recorded episodes (the event study).

    posts: per episode, posterior states [L, ...] (stoch, context, gate, ...; the mode, not a
    sample); actions: per episode [L, A] network inputs, row t the action taken at step t. From
    each accepted ETM boundary tau_i, the ETM chains k event steps from [z_{tau_i}, m_{tau_i}],
    and the world model's prior is rolled (mode, no sampling) from the posterior state at
    tau_i under the recorded actions to tau_{i+k}; both are compared with the posterior z at
    tau_{i+k} (`multi_event_mse`). Rows: starting boundaries, nan where fewer than k follow.
    """
    from s2hwm.events.acceptance import accept_etm

    device = next(wm.parameters()).device
    etm_rows, rssm_rows = [], []
    for post, act in zip(posts, actions):
        post = {k: v.to(device) for k, v in post.items()}
        act = act.to(device)
        L = post["stoch"].shape[0]
        is_first = torch.zeros(1, L, dtype=torch.bool, device=device)
        is_first[0, 0] = True
        bounds = accept_etm(
            post["gate"][None], is_first, events_cfg.etm_threshold, events_cfg.etm_max_len
        )[0]
        b = torch.nonzero(bounds).flatten()
        if len(b) < 2:
            continue
        starts = b[:-1]  # [N]
        i = torch.arange(len(starts), device=device)[:, None]
        k = torch.arange(1, max_events + 1, device=device)[None]
        ends = b[torch.clamp(i + k, max=len(b) - 1)]  # [N, K] tau_{i+k}, clamped past the last
        valid = (i + k < len(b)).cpu().numpy()
        targets = post["stoch"][ends]  # [N, K, Z]
        m = post.get("context")
        chain = etm.chain(post["stoch"][starts], None if m is None else m[starts], max_events)
        etm_err = multi_event_mse(chain["z"].transpose(0, 1).cpu().numpy(), targets.cpu().numpy())
        # The prior rolled from every start at once under its own recorded actions.
        span = int((ends[:, -1] - starts).max())
        state = {k: v[starts] for k, v in post.items() if k in wm.rssm.initial(1)}
        stoch = [state["stoch"]]
        for j in range(span):
            a = act[torch.clamp(starts + j, max=L - 1)]
            state = wm.img_step(state, a, sample=False)
            stoch.append(state["stoch"])
        rolled = torch.stack(stoch, 1)  # [N, span + 1, Z]
        offsets = ends - starts[:, None]  # [N, K]
        pred = torch.gather(rolled, 1, offsets[..., None].expand(-1, -1, rolled.shape[-1]))
        rssm_err = multi_event_mse(pred.cpu().numpy(), targets.cpu().numpy())
        etm_rows.append(np.where(valid, etm_err, np.nan))
        rssm_rows.append(np.where(valid, rssm_err, np.nan))
    if not etm_rows:
        raise NotAvailable("fewer than two ETM boundaries in every held-out episode")
    return np.concatenate(etm_rows), np.concatenate(rssm_rows)


def compare(etm_err: np.ndarray, rssm_err: np.ndarray) -> dict[str, Any]:
    """Per k: mean raw MSE of each model, each model's error over its own one-event MSE
    (`normalise`, as the report draws it), and the ETM/RSSM ratio of both; the ratio of the
    normalised means pooled over k >= 2 ("ratio_k2plus"), and counts. Lists are length K.
    NotAvailable where a model's one-event error is 0 or undefined (e.g. an ETM that predicts
    a small deterministic task exactly): there is nothing to normalise by."""
    normed = []
    for name, err in (("ETM", etm_err), ("RSSM", rssm_err)):
        try:
            normed.append(normalise(err))
        except ValueError as exc:
            raise NotAvailable(f"the {name}'s {exc}") from exc
    etm_n, rssm_n = normed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = {
            "etm_mse": np.nanmean(etm_err, 0).tolist(),
            "rssm_mse": np.nanmean(rssm_err, 0).tolist(),
            "etm_norm": np.nanmean(etm_n, 0).tolist(),
            "rssm_norm": np.nanmean(rssm_n, 0).tolist(),
            "count": np.sum(np.isfinite(etm_err), 0).tolist(),
        }
        out["ratio_norm"] = (np.array(out["etm_norm"]) / np.array(out["rssm_norm"])).tolist()
        out["ratio_mse"] = (np.array(out["etm_mse"]) / np.array(out["rssm_mse"])).tolist()
        out["ratio_k2plus"] = float(np.nanmean(etm_n[:, 1:]) / np.nanmean(rssm_n[:, 1:]))
        out["ratio_mse_k2plus"] = float(np.nanmean(etm_err[:, 1:]) / np.nanmean(rssm_err[:, 1:]))
    return out


# ---- extraction from a trained agent ---------------------------------------------------------
def _episode_posteriors(agent, env, seed: int) -> dict[str, Any]:
    """Run one deterministic episode (the posterior's draws seeded by `seed`, as evaluation
    seeds them); keep the posterior latent of every step ([T] lists)."""
    obs, _ = env.reset(seed=seed)
    state, latents, first, done = None, [], True, False
    with seeded(seed):
        while not done:
            action, state, _ = agent.policy(obs[None], np.array([first]), state, mode="eval")
            latents.append({k: v[0].detach() for k, v in state["latent"].items()})
            obs, _, term, trunc, _ = env.step(action[0])
            first, done = False, term or trunc
    return {k: torch.stack([lat[k] for lat in latents]) for k in latents[0]}


@torch.no_grad()
def errors_from_agent(agent, make_env, episodes: int, seed: int, events_cfg, max_events: int = 5):
    """ETM and policy-conditioned RSSM errors [N, K] from evaluated episodes (paper Fig.
    multievent_prediction): from the posterior z at ETM boundary tau_i, the ETM chains k event
    steps and the world model imagines (with the agent's own manager and worker) up to
    tau_{i+k}; both are compared with the posterior z at tau_{i+k}. Rows: starting boundaries.
    """
    from s2hwm.events.acceptance import accept_etm

    if getattr(agent, "etm", None) is None or not hasattr(agent, "imagine"):
        raise NotAvailable("the agent has no ETM or no hierarchical imagination")
    etm_rows, rssm_rows = [], []
    env = make_env(0)
    try:
        for ep in range(episodes):
            post = _episode_posteriors(agent, env, seed + ep)
            T = post["stoch"].shape[0]
            is_first = torch.zeros(1, T, dtype=torch.bool)
            is_first[0, 0] = True
            bounds = accept_etm(
                post["gate"][None], is_first, events_cfg.etm_threshold, events_cfg.etm_max_len
            )[0]
            b = torch.nonzero(bounds).flatten().tolist()
            for i in range(len(b) - 1):
                k_max = min(max_events, len(b) - 1 - i)
                targets = post["stoch"][b[i + 1 : i + 1 + k_max]]  # [K, Z]
                m = post.get("context")
                chain = agent.etm.chain(
                    post["stoch"][b[i]][None], None if m is None else m[b[i]][None], k_max
                )
                etm_err = ((chain["z"][:, 0] - targets) ** 2).mean(-1)
                start = {k: v[b[i]][None] for k, v in post.items()}
                traj = agent.imagine(start, b[i + k_max] - b[i])
                offsets = [b[i + k] - b[i] for k in range(1, k_max + 1)]
                rssm_err = ((traj["stoch"][offsets, 0] - targets) ** 2).mean(-1)
                pad = [np.nan] * (max_events - k_max)
                etm_rows.append(list(etm_err.cpu().numpy()) + pad)
                rssm_rows.append(list(rssm_err.cpu().numpy()) + pad)
    finally:
        env.close()
    if not etm_rows:
        raise NotAvailable(f"fewer than two ETM boundaries in each of {episodes} episodes")
    return np.array(etm_rows, dtype=np.float64), np.array(rssm_rows, dtype=np.float64)


def errors_from_checkpoint(
    run_dir: str | Path, checkpoint: str | Path, episodes: int = 5, setting: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Load a run's checkpoint, compute `errors_from_agent` on `episodes` eval episodes and save
    them to RUN_DIR/eval/event_prediction_<step>.npz (read back by `errors_from_archives`)."""
    from s2hwm import config as config_lib
    from s2hwm.agents.agent import make_agent
    from s2hwm.training.checkpoint import load_checkpoint
    from s2hwm.training.envs import make_env
    from s2hwm.training.evaluate import eval_seed

    data = load_checkpoint(checkpoint)
    cfg = config_lib.from_dict(data["config"])
    env_cfg = config_lib.to_dict(cfg)["env"]
    seed = eval_seed(cfg.seed)

    def make(i: int):
        return make_env(env_cfg, seed + i, randomize=False, setting=setting)

    probe = make(0)
    agent = make_agent(cfg, probe.observation_space, probe.action_space)
    probe.close()
    agent.load_state(data["agent"])
    agent.eval()
    etm, rssm = errors_from_agent(agent, make, episodes, seed, cfg.events, cfg.etm.chain + 2)
    step = int(data["counters"]["env_steps"])
    np.savez(
        Path(run_dir) / "eval" / f"event_prediction_{step}.npz", etm_error=etm, rssm_error=rssm
    )
    return etm, rssm


# ---- the manager's bootstrap against Monte-Carlo returns ------------------------------------
def monte_carlo_returns(reward: np.ndarray, gamma: float) -> np.ndarray:
    """reward [L]: r[t], received on acting at step t -> G [L], G_t = sum_k gamma^k r[t + k]
    up to the episode's end (the value V(s_t) estimates; truncated where the episode was).
    One episode through `losses.discounted_returns` (no terminal or reset inside it)."""
    r = torch.as_tensor(np.asarray(reward, np.float64))[:, None]
    keep = torch.ones_like(r)
    return discounted_returns(r, keep, torch.zeros_like(r, dtype=torch.bool), gamma)[:, 0].numpy()


def agreement(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Pearson correlation (nan when either side is constant), mean absolute error and mean
    error (bias) of predictions [N] against targets [N]."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if len(pred) < 2 or pred.std() == 0 or target.std() == 0:
        corr = float("nan")
    else:
        corr = float(np.corrcoef(pred, target)[0, 1])
    return {
        "corr": corr,
        "mae": float(np.abs(pred - target).mean()),
        "bias": float((pred - target).mean()),
    }


@torch.no_grad()
def bootstrap_vs_returns(agent, make_env, episodes: int, seed: int, gamma: float) -> dict:
    """How well the manager's bootstraps predict the return (Eq. manager-bootstrap).

    The agent plays `episodes` episodes in train mode (the policy that fills its replay; env i
    from `make_env(i)`, reset with seed + i). At every step's posterior state it computes
    B_short (the manager critic's value), B_event (K chained ETM steps, then the critic) and
    their mix B_M exactly as its imagination does at the horizon (`agent.bootstrap`), and
    compares each with the discounted Monte-Carlo return of the extrinsic reward from that
    step (`monte_carlo_returns`, the manager critic's target). -> {"steps", "episodes",
    "truncated" (episodes ended by the time limit, whose returns are cut short), and for
    "b_short", "b_event" (absent without an ETM), "b_m": `agreement`}.
    """
    preds: dict[str, list] = {"b_short": [], "b_event": [], "b_m": []}
    returns, truncated = [], 0
    for ep in range(episodes):
        env = make_env(ep)
        try:
            obs, _ = env.reset(seed=seed + ep)
            state, latents, rewards, first, done = None, [], [], True, False
            while not done:
                action, state, _ = agent.policy(obs[None], np.array([first]), state, mode="train")
                latents.append({k: v[0].float() for k, v in state["latent"].items()})
                obs, r, term, trunc, _ = env.step(action[0])
                rewards.append(float(r))
                first, done = False, term or trunc
            truncated += int(trunc and not term)
        finally:
            env.close()
        post = {k: torch.stack([lat[k] for lat in latents]) for k in latents[0]}
        traj = {"feat": agent.wm.feat(post)[None], "stoch": post["stoch"][None]}
        if "context" in post:
            traj["context"] = post["context"][None]
        b_m, b_short, b_event = agent.bootstrap(traj)
        preds["b_short"].append(b_short.float().cpu().numpy())
        preds["b_m"].append(b_m.float().cpu().numpy())
        if b_event is not None:
            preds["b_event"].append(b_event.float().cpu().numpy())
        returns.append(monte_carlo_returns(np.array(rewards), gamma))
    target = np.concatenate(returns)
    out: dict = {"steps": len(target), "episodes": episodes, "truncated": truncated}
    out["return_mean"] = float(target.mean())
    for name, values in preds.items():
        if values:
            out[name] = agreement(np.concatenate(values), target)
    return out
