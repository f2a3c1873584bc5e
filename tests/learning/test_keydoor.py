"""Learning test: S²-HWM (debug preset) on the two-stage KeyDoor task (envs/toy.py).

Two claims on each trained agent (one run per seed, `trained` fixture; seed 0 in the default
suite, seeds 1 and 2 with `-m slow`):
1. the deterministic policy succeeds in >= 90% of evaluation episodes;
2. accepted manager boundaries fall near the stage change (the key pickup) more often than
   boundaries placed at random at the same rate, by at least 0.3 (recall >= chance + 0.3).

Task: KeyDoor with the key beyond the door (length 6, start 0, door 1, key 5) and the key flag
hidden, so the way to the key passes the door without it and the stage is held only in memory.
Settings beyond the debug preset are in OVERRIDES, each with its reason; the context model is
the method's default (config.CONTEXT_MODEL: the coarse path's own h-free latent, the coarse
return target, the `through` gate gradient, the sparsity warmup, the context trained by the
coarse path only; docs/design.md §2), and so are the hierarchy's (worker goal weight 0.1, both
entropy targets 0.5; §5). Measured on this test's settings at the defaults (the posterior
sampled in evaluation), one run per seed, 2000 env steps, AMD EPYC, one thread
(docs/results/learning/toy.md, "The context trained by the coarse path only"): success 1.00
on seeds 0-7; manager boundaries at the pickup 0.98, 0.96, 1.00, 1.00, 0.81, 1.00, 1.00, 1.00
against chance 0.58, 0.56, 0.57, 0.55, 0.58, 0.55, 0.54, 0.55 over 48 episodes, so claim 2
fails on seed 4 (it held on all 8 with `world_model.context_grad=all`, 0.94 vs 0.58 there).
With the goal weight 1 and fixed entropy scales
both claims held on seeds 0, 1 and 7 only (the worker's goal advantage held it from the
task); with the goal weight 0.1 alone on 5 of 8 (seed 0's manager collapsed onto one code).
A result that holds for some seeds only is a finding (docs/paper_to_code.md).

Alignment measure (`s2hwm.analysis.alignment`, shared with `s2hwm report`): for an episode whose
key pickup happens at step k (first step whose phase is "door", KeyDoor's only phase change), a
hit is an accepted boundary at any step in [k - 2, k + 2]. Step 0 is excluded: an episode start
is always a boundary by rule, so it says nothing about the event evidence. Chance: the same
number of boundaries (steps >= 1) placed uniformly at random among the episode's steps >= 1; the
probability that at least one lands in the window is 1 - C(L - w, n) / C(L, n)
(hypergeometric), averaged over episodes like the hits.

The measure itself is tested on hand-made episodes in tests/analysis/test_alignment.py;
`s2hwm events --run RUN_DIR` judges such a run's world model on fresh oracle episodes.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from s2hwm.analysis.alignment import boundary_alignment
from s2hwm.config import EventsConfig, make_config
from s2hwm.events.acceptance import accept_etm
from s2hwm.training.loop import Trainer

WINDOW = 2


def test_etm_boundaries_of_one_episode():
    # ETM boundaries of one episode: its start, an open gate, then every etm_max_len steps.
    gates = np.zeros((20, 2), np.float32)
    gates[4, 1] = 1.0
    ev = EventsConfig(etm_threshold=1.0, etm_max_len=8)
    assert np.flatnonzero(etm_boundaries(gates, ev)).tolist() == [0, 4, 12]


def _rollouts(agent, env_id: str, episodes: int, seed: int, mode: str):
    """Episodes of the trained agent with per-step phases and extras (batched, like eval)."""
    envs = [gym.make(env_id) for _ in range(min(8, episodes))]
    out = []
    try:
        for start in range(0, episodes, len(envs)):
            k = min(len(envs), episodes - start)
            resets = [env.reset(seed=seed + start + i) for i, env in enumerate(envs[:k])]
            obs = np.stack([o for o, _ in resets])
            phases = [[info["phase"]] for _, info in resets]
            bounds = [[] for _ in range(k)]
            gates = [[] for _ in range(k)]
            success = [0.0] * k
            first = np.ones(k, bool)
            active = np.ones(k, bool)
            state = agent.initial_state(k)
            while active.any():
                with torch.no_grad():
                    action, state, extras = agent.policy(obs, first, state, mode=mode)
                first[:] = False
                for i in np.flatnonzero(active):
                    bounds[i].append(bool(extras["boundary"][i]))
                    gates[i].append(np.asarray(extras["gate"][i], np.float32))
                    o, _, term, trunc, info = envs[i].step(int(action[i]))
                    obs[i] = o
                    if term or trunc:
                        active[i] = False
                        success[i] = float(info["is_success"])
                    else:
                        phases[i].append(info["phase"])
            out += [(p, b, s, np.stack(g)) for p, b, s, g in zip(phases, bounds, success, gates)]
    finally:
        for env in envs:
            env.close()
    return out


class HiddenKeyDoor(gym.ObservationWrapper):
    """KeyDoor with the key flag blanked: the stage is held only in memory.

    With the flag visible the observation is Markov and the coarse model (THICK) has no reason
    to open a gate anywhere; hiding it makes the key pickup the one change the context must
    record for the coarse reward and continue heads to predict the door.
    """

    def observation(self, obs):
        obs = np.array(obs, copy=True)
        obs[-1] = 0.0
        return obs


def _make_hidden(**kwargs):
    from s2hwm.envs.toy import KeyDoor

    return HiddenKeyDoor(KeyDoor(**kwargs))


# The key beyond the door: start 0, door 1, key 5 (the agent passes the door without the key).
LAYOUT = {"length": 6, "start": 0, "door": 1, "key": 5}
ENV_ID = "s2hwm-test/HiddenKeyDoor-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=_make_hidden, kwargs=LAYOUT)

# Debug preset plus the settings this 9-24 step task needs (each with its reason):
OVERRIDES = {
    "env": {"name": ENV_ID, "obs": "state", "kwargs": LAYOUT},
    "train": {
        "steps": 2000,  # the tuning runs solved this layout by 1500-2000 steps
        "train_ratio": 256.0,  # updates are the budget; env steps are cheap here
        "eval_every": 100_000,  # evaluated once at the end, below
        "eval_episodes": 0,
        "checkpoint_every": 100_000,
        "log_every": 250,
        "threads": 1,  # tiny networks: one thread is as fast and never oversubscribes 2 cores
    },
    # lr 1e-3 / 3e-4 as the flat agent's Corridor tuning: DreamerV3's 1e-4 / 3e-5 need far
    # more updates than 10 minutes allow on a toy task.
    "actor_critic": {"actor_lr": 3e-4, "critic_lr": 3e-4},
    # The context model is the method's default (config.CONTEXT_MODEL).
    "world_model": {"lr": 1e-3},
    # Episodes are 9-24 steps: the default ETM max length (32) is sized for 300-step
    # PegTransfer episodes. The manager's gaps are the defaults (min 4, max 8).
    "events": {"etm_max_len": 8},
}


SEEDS = [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]


@pytest.fixture(scope="module", params=SEEDS)
def trained(request, tmp_path_factory):
    """(config, trained agent, training seconds): one run per seed, shared by the tests below."""
    seed = request.param
    torch.manual_seed(seed)
    cfg = make_config("s2hwm", "debug", {**OVERRIDES, "seed": seed})
    start = time.perf_counter()
    trainer = Trainer(cfg, tmp_path_factory.mktemp(f"keydoor{seed}") / "run", progress=False)
    trainer.run()
    return cfg, trainer.agent, time.perf_counter() - start


def test_s2hwm_solves_keydoor(trained):
    cfg, agent, train_s = trained
    evals = _rollouts(agent, ENV_ID, 16, 1_000_000, mode="eval")
    success = float(np.mean([s for _, _, s, _ in evals]))
    print(f"seed {cfg.seed}: train {train_s:.0f}s, eval success {success:.2f}")
    assert success >= 0.9, (
        f"seed {cfg.seed}: eval success {success:.2f} < 0.90 after {train_s:.0f}s"
    )


def etm_boundaries(gates, ev) -> np.ndarray:
    """accept_etm on one episode's gates [L, d] (step 0 is the episode start). -> [L] bool"""
    g = torch.as_tensor(gates)[None]
    first = torch.zeros(1, len(gates), dtype=torch.bool)
    first[0, 0] = True
    return accept_etm(g, first, ev.etm_threshold, ev.etm_max_len)[0].numpy()


def test_s2hwm_event_boundaries_align_with_the_stage_change(trained):
    """Claim 2: on the agent's own train-mode episodes (the policy that fills its replay), the
    manager's accepted boundaries hit the key pickup at least 0.3 more often than chance."""
    cfg, agent, train_s = trained
    rollouts = _rollouts(agent, ENV_ID, 48, 2_000_000, mode="train")
    manager = boundary_alignment([(p, b) for p, b, _, _ in rollouts], WINDOW)
    hit, chance, n = manager.hit, manager.chance, manager.changes
    etm = boundary_alignment([(p, etm_boundaries(g, cfg.events)) for p, _, _, g in rollouts])
    etm_hit, etm_chance = etm.hit, etm.chance
    open_frac = float(np.mean([g.mean() for *_, g in rollouts]))
    print(
        f"seed {cfg.seed}: train {train_s:.0f}s, gate open {open_frac:.3f}; manager boundary "
        f"within +/-{WINDOW} of the key pickup: {hit:.2f} vs chance {chance:.2f} over {n} "
        f"episodes; ETM boundary: {etm_hit:.2f} vs chance {etm_chance:.2f}"
    )
    assert n >= 10, f"seed {cfg.seed}: only {n} rollouts picked up the key"
    assert hit >= chance + 0.3, (
        f"seed {cfg.seed}: boundary hit rate {hit:.2f} < chance {chance:.2f} + 0.3"
    )
