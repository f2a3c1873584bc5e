"""Typed configuration: one dataclass per part, presets and methods as named overlays.

A `Config` is built as: defaults -> preset overlay (`debug`, `cpu`, `paper`) -> method overlay
(`s2hwm`, `gas_dreamerv3`, ...) -> user `--set key=value` overrides. Every step is validated:
unknown keys and values of the wrong type are errors that name the key and what is allowed.
Each field's comment gives its meaning and the source of its default (paper, docs/design.md, or the
DreamerV3/THICK/Director reference).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


@dataclass
class EnvConfig:
    name: str = "peg_transfer"  # "peg_transfer", a registered Gymnasium id, or "module:Class"
    setting: str = "single"  # single | repeat | perturb (PegTransfer only)
    obs: str = "dsa4"  # dsa4 | rgb | state (PegTransfer only)
    action_mode: str = "discrete"  # discrete (9 GAS actions) | continuous (SurRoL 5-D)
    randomize: bool = True  # GAS depth-window/camera randomisation + image noise, training only
    num_envs: int = 1  # environments stepped in parallel during training
    parallel: bool = False  # subprocess vector env (True) or in-process (False)
    kwargs: dict = field(default_factory=dict)  # extra constructor arguments for the env


@dataclass
class WorldModelConfig:
    # Sizes (docs/design.md §10; DreamerV3 12M is deter 2048 / hidden 256 / classes 16 / depth 16).
    deter: int = 256
    hidden: int = 256
    stoch: int = 32  # number of categorical latents
    classes: int = 32  # classes per latent
    units: int = 256  # MLP width of encoder/decoder/heads
    mlp_layers: int = 2
    cnn_depth: int = 16
    gru_blocks: int = 8  # block-diagonal GRU
    act: str = "silu"  # silu (DreamerV3) | elu (DreamerV2)
    norm: str = "layer"  # layer | none
    unimix: float = 0.01  # uniform mix of RSSM categoricals (DreamerV3)
    symlog_inputs: bool = True  # symlog vector inputs/targets (DreamerV3); False for DreamerV2
    twohot: bool = True  # twohot reward head (DreamerV3); False -> Gaussian MSE (DreamerV2)
    bins: int = 255  # twohot bins in symlog space on [-20, 20]
    # KL (DreamerV3 paper): dyn 0.5, rep 0.1, free bits 1 nat; DreamerV2 uses balance 0.8.
    free_bits: float = 1.0
    dyn_scale: float = 0.5
    rep_scale: float = 0.1
    kl_balance: float = -1.0  # >= 0 switches to DreamerV2 KL balancing with this alpha
    kl_scale: float = 1.0  # DreamerV2 KL scale (used only with kl_balance >= 0)
    image_scale: float = 1.0
    vector_scale: float = 1.0
    reward_scale: float = 1.0
    cont_scale: float = 1.0
    lr: float = 1e-4
    eps: float = 1e-8
    grad_clip: float = 1000.0
    # Sparse context dynamics (paper Eq. sparse-context-update; THICK ContextRSSM).
    context: bool = False
    context_size: int = 16
    gate_noise: float = 0.1  # std of gate pre-activation noise, training only
    # Weight of mean(g) (L0 sparsity). THICK uses 1, 10 or 25 by task; 3 from a sweep of the
    # world model alone on oracle episodes with THICK's model (`s2hwm events --set
    # world_model.lambda_sparse=X`): 10 closed every gate on KeyDoor, 3 left 4.5% open on
    # PegTransfer. With S²-HWM's context model (CONTEXT_MODEL) 6 left 2 of 5 KeyDoor seeds
    # marking the pickup, against 4 of 5 at 3 (docs/results/events/README.md).
    lambda_sparse: float = 3.0
    # World-model updates over which the sparsity weight ramps linearly from 0 to lambda_sparse
    # (0: full weight from the first update).
    sparse_warmup: int = 0
    # Context changes per replayed sequence that the sparsity loss does not charge (one change of
    # every context dim at one step counts 1; 0: every change is charged).
    sparse_free: float = 0.0
    # What the sparsity loss charges: "gate" = each open context dim, 1 / context_size each
    # (THICK), or "step" = each step with any open gate, 1 however many dims open (what the
    # acceptance rules count as an event; with "gate" a one-dim change costs 1/16 of an event).
    sparse_unit: str = "gate"
    # > 0: lambda_sparse is adapted by dual ascent so that the context-change rate (fraction of
    # replayed steps, episode starts excluded, with any open gate) stays near this target;
    # lambda_sparse is then only its initial value (as Director adapts its goal KL weight);
    # the ascent starts after `sparse_warmup`.
    # 0: a fixed lambda_sparse (THICK).
    target_change_rate: float = 0.0
    # Step of the dual ascent on log(lambda_sparse) per update, scaled by the relative error
    # (rate - target) / target and clipped to +-1 per update.
    sparse_dual_lr: float = 0.05
    coarse_scale: float = 1.0  # weight of coarse prior KL and coarse heads
    # THICK has a coarse image decoder; off by default: the image decoder is the costliest head
    # on CPU (vector observations always get a coarse decoder).
    coarse_image: bool = False
    # What the coarse heads read besides m: "stoch" = z_t (THICK, docs/design.md §2) or
    # "embed" = the observation's embedding e_t, which holds no memory, so what the observation
    # does not show (a held key) must come from m (docs/paper_to_code.md: with "stoch" the
    # posterior z copies the stage from h and the context is never needed on KeyDoor).
    coarse_input: str = "stoch"
    # What the posterior q(z_t | ...) reads besides e_t: "full" = [h_t, m_t] (DreamerV3, THICK)
    # or "context" = m_t only, so z_t holds what the observation shows plus the context and
    # cannot copy a stage that only the GRU h remembers; the coarse prior, the coarse heads and
    # the context cell, which all read z, then learn the stage only from m (docs/design.md §2).
    posterior_input: str = "full"
    # True: the coarse path (context cell, coarse prior, coarse heads) has its own latent z^c,
    # inferred by q_c(z^c_t | m_t, e_t) without h and rolled by the coarse prior in
    # imagination, so it holds only what the observation shows plus m, while the fine model
    # keeps DreamerV3's posterior (docs/design.md §2). False: the coarse path reads z (THICK).
    coarse_latent: bool = False
    # Whether the coarse prior reads a_{t-1}: True = p_c(z^c_t | m_t, z^c_{t-1}, a_{t-1}) (THICK);
    # False = p_c(z^c_t | m_t, z^c_{t-1}), so what the actions do to the coarse path must be
    # written into m by the context cell (which reads a_{t-1}): m then holds the current
    # behaviour and changes where it changes, also in a task whose observation is Markov.
    coarse_action: bool = True
    # Whether the coarse prior reads the previous coarse latent: True = p_c(z^c_t | m_t,
    # z^c_{t-1}, a_{t-1}) (THICK); False = p_c(z^c_t | m_t, a_{t-1}), so what persists from
    # step to step (a held block, a block at rest) reaches the coarse prior only through m, and
    # with a Markov observation the context is still needed to carry it (docs/design.md §2).
    coarse_stoch: bool = True
    # Target of the coarse reward head: 0 = the reward r_t (THICK); in (0, 1) = the discounted
    # return sum_k coarse_return^k r_{t+k} within the replayed sequence, so that the coarse
    # model needs the stage on every step between an event and the reward it leads to, not only
    # at the reward (docs/design.md §2).
    coarse_return: float = 0.0
    # What trains the context cell and the coarse latent: "all" = every loss (THICK: the fine
    # model's losses reach m through h, the priors, the posterior and the heads; the coarse
    # posterior's losses reach the encoder) or "coarse" = the coarse path's losses and the
    # sparsity penalty only: the fine model reads sg(m) and the coarse posterior sg(e), so the
    # fine model learns as plain DreamerV3 with m as one more input (docs/design.md §2).
    context_grad: str = "all"
    # Gradient of the gate rho = ReLU(tanh(pre)): "relu" (THICK/GateL0RD: none while closed) or
    # "through" (tanh's gradient also where closed; same forward values) or "through_candidate"
    # ("through", and the candidate m~ gets the gradient of an open gate, d m / d m~ = 1).
    gate_grad: str = "relu"
    # World-model training calls with `relu` gate gradients before `gate_grad` applies (0: from
    # the start). An experiment knob (docs/paper_to_code.md), not in the paper.
    gate_grad_after: int = 0


@dataclass
class ActorCriticConfig:
    horizon: int = 15  # imagination horizon H (DreamerV3)
    gamma: float = 0.997  # 1 - 1/333
    lam: float = 0.95  # lambda-return
    actor_lr: float = 3e-5
    critic_lr: float = 3e-5
    eps: float = 1e-5
    grad_clip: float = 100.0
    entropy: float = 3e-4
    unimix: float = 0.01  # policy unimix (discrete)
    slow_critic_rate: float = 0.02  # EMA rate of the slow critic
    slow_critic_reg: float = 1.0  # weight of the slow-critic regulariser
    retnorm_decay: float = 0.99  # EMA of return percentiles
    retnorm_low: float = 0.05  # P5
    retnorm_high: float = 0.95  # P95
    retnorm_limit: float = 1.0  # divide by max(limit, P95 - P5)
    actor_grad: str = "auto"  # auto | reinforce | dynamics (auto: reinforce for discrete)
    # Posterior states imagination starts from in one update, drawn without replacement from
    # the batch's B x T; 0 (DreamerV3, Director): all of them. Imagination and the policy
    # losses grow with this count and dominate a CPU update (docs/design.md §7).
    imag_starts: int = 0
    # Whether imagination may start from demonstration states (rows the oracle acted on in
    # the prefill, marked in the batch). False: the policies imagine from the agent's own
    # experience only, while the world model and the replay value loss still learn from the
    # demonstrations (docs/design.md §7).
    demo_starts: bool = True
    # Weight of the critic's replay value loss: lambda-returns of the replayed real rewards,
    # bootstrapped by the imagination returns (DreamerV3's current code, weight 0.3; its 2023
    # paper has none). 0: off (docs/design.md §7).
    repval: float = 0.0


@dataclass
class EventsConfig:
    # Acceptance rules on event evidence g (docs/design.md §3).
    manager_threshold: float = 1.0  # sum_i g_{t,i} needed to accept a manager update
    manager_min_gap: int = 4
    # The longest a goal is held when no gate opens (Director's K = 8; docs/design.md §3).
    manager_max_gap: int = 8
    fixed_k: int = 0  # > 0: manager every K steps, ignoring g (w/o Event-Gated Updates, K = 15)
    etm_threshold: float = 1.0
    etm_max_len: int = 32


@dataclass
class ETMConfig:
    enabled: bool = False
    modes: int = 8  # categorical transition modes u
    units: int = 512
    layers: int = 3
    kl_balance: float = 0.8
    kl_scale: float = 1.0
    lr: float = 1e-4
    grad_clip: float = 100.0
    chain: int = 3  # K chained ETM steps in B_event
    omega: float = 0.5  # B_M = (1 - omega) B_short + omega B_event


@dataclass
class HierarchyConfig:
    enabled: bool = False
    codes: int = 64  # codebook size
    goal_units: int = 512
    goal_kl_target: float = 3.0  # nats, beta adapted to hold it
    # Which replayed states train the goal autoencoder: "boundaries" (h at accepted manager
    # boundaries: what a segment reaches) or "all" (every replayed posterior state, Director;
    # it broke the hidden-key KeyDoor test, docs/results/learning/toy.md).
    goal_states: str = "boundaries"
    horizon: int = 16  # imagination horizon with the hierarchy (Director)
    # Weights of the worker's two normalised advantages (docs/design.md §5). Goal 0.1 (ours;
    # Director: 1): at 1 the dense goal advantage, O(1) from the first update, outweighs the
    # extrinsic one, which is ~0 until the task is solved, and holds the worker away from it.
    worker_goal_weight: float = 0.1
    worker_extr_weight: float = 1.0  # ours (Director: 0); docs/design.md §5
    manager_extr_weight: float = 1.0
    manager_expl_weight: float = 0.1
    manager_entropy: float = 1e-3  # the manager's entropy bonus scale (its start if adapted)
    # Normalised entropy (0 deterministic, 1 broadest) each policy is held at by adapting its
    # bonus scale (Director: 0.5 for both; agents/entropy.py); 0: a fixed scale, the worker's
    # actor_critic.entropy and the manager's manager_entropy. With fixed scales the manager
    # collapses onto one code and the worker onto one action before the task is solved
    # (docs/results/learning/toy.md, "Both entropy targets at the goal weight 0.1").
    worker_entropy_target: float = 0.5
    manager_entropy_target: float = 0.5
    # Goal and exploration returns ignore episode ends (ours: with a dense positive bonus cut
    # at termination, the worker learned to avoid finishing KeyDoor; see docs/paper_to_code.md).
    intrinsic_through_terminals: bool = True


@dataclass
class TrainConfig:
    steps: int = 100_000  # total env steps
    batch_size: int = 16
    batch_length: int = 64
    train_ratio: float = 64.0  # replayed steps per env step (docs/design.md §7: 64 cpu, 512 paper)
    replay_capacity: int = 500_000
    replay_chunk: int = 1024  # steps per persisted replay chunk
    prefill_random: int = 7000  # GAS: 7k random + 3k scripted-oracle steps
    prefill_oracle: int = 3000
    # Share of oracle prefill steps that take a uniformly random action instead (all envs at
    # once). 0: pure demonstrations, which show the world model nothing of what other actions
    # do in the task's later phases (docs/results/learning/peg_transfer.md, entry 5).
    prefill_oracle_eps: float = 0.0
    # Share of each batch's sequences drawn from the oracle prefill steps while replay holds
    # them (the rest uniform over replay). 0 (GAS): uniform replay only, so the few oracle
    # episodes fade to a small share of what the model trains on as the run grows.
    oracle_fraction: float = 0.0
    eval_every: int = 10_000
    eval_episodes: int = 10
    # The posterior z while acting in evaluation: "sample" (as in training and as DreamerV3
    # acts in every mode; the policies still take their mode, and evaluation seeds the draws,
    # so a rerun reproduces) or "mode" (the argmax of each categorical, a latent training never
    # samples: on KeyDoor the hierarchy's deterministic policy failed under it where its
    # training-mode episodes succeeded; docs/results/learning/toy.md).
    eval_posterior: str = "sample"
    checkpoint_every: int = 5000
    log_every: int = 1000
    device: str = "cpu"
    precision: str = "fp32"  # fp32 | bf16 (bf16 autocast for matmuls)
    threads: int = 0  # torch threads, 0 = leave as is
    keep_checkpoints: int = 3  # newest checkpoints kept in RUN_DIR/checkpoints (>= 1)
    keep_eval_checkpoints: bool = False  # also keep the checkpoints at eval steps (analyses)
    # torch.compile the world model's step, heads and the policies (mode "default"); off by
    # default: it costs compile time at start and after every shape change (bench/README.md).
    compile: bool = False
    # Which loop trains the method: "dreamer" (this package's world-model loop) or a baseline's
    # registered runner (training/methods.py; method `ppo` sets "ppo").
    runner: str = "dreamer"


@dataclass
class PPOConfig:
    # stable-baselines3 PPO defaults (Schulman et al. 2017; sb3 2.x), used by method `ppo` only.
    policy: str = "auto"  # auto (CnnPolicy for images, MlpPolicy otherwise) | CnnPolicy | MlpPolicy
    n_steps: int = 2048  # env steps per rollout (per environment)
    batch_size: int = 64
    n_epochs: int = 10
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5


@dataclass
class Config:
    method: str = "gas_dreamerv3"
    preset: str = "cpu"
    seed: int = 0
    env: EnvConfig = field(default_factory=EnvConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    actor_critic: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    events: EventsConfig = field(default_factory=EventsConfig)
    etm: ETMConfig = field(default_factory=ETMConfig)
    hierarchy: HierarchyConfig = field(default_factory=HierarchyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)


# Named overlays: nested dicts of overrides applied on top of the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    # Seconds per run: for tests and smoke checks. Learning rates 10x the DreamerV3 ones and one
    # update per env step: measured, the toy Corridor is then solved in ~1k env steps
    # (tests/training/test_learning.py); with the paper rates it was not solved in 1.5k steps
    # at ratio 256. One torch thread: these nets are too small to gain from more, and two
    # threads on a busy 2-core machine made each update ~10x slower.
    "debug": {
        "world_model": {
            "deter": 64,
            "hidden": 64,
            "stoch": 8,
            "classes": 8,
            "units": 64,
            "mlp_layers": 1,
            "cnn_depth": 4,
            "gru_blocks": 1,
            "lr": 1e-3,
        },
        "actor_critic": {"actor_lr": 3e-4, "critic_lr": 3e-4},
        "etm": {"units": 64, "layers": 2},
        "hierarchy": {"goal_units": 64, "codes": 16},
        "train": {
            "batch_size": 8,
            "batch_length": 16,
            "train_ratio": 128.0,
            "threads": 1,
            "replay_capacity": 20_000,
            "prefill_random": 500,
            "prefill_oracle": 0,
            "eval_every": 1000,
            "eval_episodes": 5,
            "checkpoint_every": 1000,
            "log_every": 200,
            "replay_chunk": 256,
        },
    },
    # A 2-core laptop.
    "cpu": {
        "world_model": {"deter": 256, "hidden": 256, "stoch": 32, "classes": 16, "units": 256},
        "train": {"train_ratio": 64.0},
    },
    # A GPU, DreamerV3 12M scale.
    "paper": {
        "world_model": {
            "deter": 2048,
            "hidden": 256,
            "stoch": 32,
            "classes": 16,
            "units": 256,
            "mlp_layers": 3,
            "cnn_depth": 32,
        },
        "train": {"train_ratio": 512.0, "device": "cuda", "precision": "bf16"},
    },
}

# The sparse-context world model of every S²-HWM method (docs/design.md §2; evidence:
# docs/results/events/README.md): the coarse path has its own h-free latent, the coarse reward
# head predicts the discounted return, a closed gate passes tanh's gradient, the sparsity
# weight ramps in over the first 1000 world-model updates, and only the coarse path's losses
# train the context (the fine model reads sg(m)).
CONTEXT_MODEL: dict[str, Any] = {
    "context": True,
    "coarse_latent": True,
    "coarse_return": 0.8,
    "gate_grad": "through",
    "sparse_warmup": 1000,
    "context_grad": "coarse",
}

METHODS: dict[str, dict[str, Any]] = {
    "gas_dreamerv3": {"env": {"obs": "dsa4"}},
    "s2hwm": {
        "env": {"obs": "dsa4"},
        "world_model": CONTEXT_MODEL,
        "etm": {"enabled": True},
        "hierarchy": {"enabled": True},
    },
    "s2hwm_fixed_k": {
        "env": {"obs": "dsa4"},
        "world_model": CONTEXT_MODEL,
        "etm": {"enabled": True},
        "hierarchy": {"enabled": True},
        "events": {"fixed_k": 15},
    },
    "s2hwm_no_etm": {
        "env": {"obs": "dsa4"},
        "world_model": CONTEXT_MODEL,
        "etm": {"enabled": False, "omega": 0.0},
        "hierarchy": {"enabled": True},
    },
    "s2hwm_flat": {"env": {"obs": "dsa4"}, "world_model": CONTEXT_MODEL},
    "dreamerv2": {
        "env": {"obs": "rgb"},
        "world_model": {
            "act": "elu",
            "symlog_inputs": False,
            "twohot": False,
            "kl_balance": 0.8,
            "kl_scale": 1.0,
            "free_bits": 0.0,
            "unimix": 0.0,
        },
        "actor_critic": {"entropy": 2e-3, "gamma": 0.99, "unimix": 0.0},
    },
    "ppo": {"env": {"obs": "rgb"}, "train": {"runner": "ppo"}},
}


class ConfigError(ValueError):
    """A bad config key or value; the message names it and what is allowed."""


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _coerce(value: Any, typ: Any, key: str) -> Any:
    """Check (and gently convert) `value` to the annotated type `typ`."""
    if isinstance(typ, types.GenericAlias) or typing.get_origin(typ) is dict or typ is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' must be a mapping, got {value!r}")
        return dict(value)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}' must be true or false, got {value!r}")
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise ConfigError(f"config key '{key}' must be an integer, got {value!r}")
        return int(value)
    if typ is float:
        if isinstance(value, str):
            # YAML 1.1 reads "1e-3" (no dot) as a string; accept it as the number it is.
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config key '{key}' must be a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}' must be a string, got {value!r}")
        return value
    return value


def apply_overrides(cfg: Any, overrides: dict[str, Any], prefix: str = "") -> None:
    """Apply a nested dict of overrides in place, validating every key and value."""
    types_ = _field_types(type(cfg))
    for key, value in overrides.items():
        full = f"{prefix}{key}"
        if key not in types_:
            allowed = ", ".join(sorted(types_))
            where = prefix.rstrip(".") or "the top level"
            raise ConfigError(f"unknown config key '{full}' (allowed in {where}: {allowed})")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{full}' is a section; set '{full}.<field>' instead")
            apply_overrides(current, value, prefix=f"{full}.")
        else:
            setattr(cfg, key, _coerce(value, types_[key], full))


def merge_overrides(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """Nested override dicts merged key by key; `extra` wins (neither input is modified)."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = value
    return out


def parse_set(items: list[str]) -> dict[str, Any]:
    """Turn `["world_model.deter=512", "seed=1"]` into a nested dict (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw != "" else ""
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def _validate(cfg: Config) -> None:
    choices = {
        "env.setting": (cfg.env.setting, ("single", "repeat", "perturb")),
        "env.obs": (cfg.env.obs, ("dsa4", "rgb", "state")),
        "env.action_mode": (cfg.env.action_mode, ("discrete", "continuous")),
        "world_model.act": (cfg.world_model.act, ("silu", "elu")),
        "world_model.norm": (cfg.world_model.norm, ("layer", "none")),
        "world_model.coarse_input": (cfg.world_model.coarse_input, ("stoch", "embed")),
        "world_model.posterior_input": (cfg.world_model.posterior_input, ("full", "context")),
        "world_model.sparse_unit": (cfg.world_model.sparse_unit, ("gate", "step")),
        "world_model.context_grad": (cfg.world_model.context_grad, ("all", "coarse")),
        "world_model.gate_grad": (
            cfg.world_model.gate_grad,
            ("relu", "through", "through_candidate"),
        ),
        "actor_critic.actor_grad": (cfg.actor_critic.actor_grad, ("auto", "reinforce", "dynamics")),
        "train.precision": (cfg.train.precision, ("fp32", "bf16")),
        "train.eval_posterior": (cfg.train.eval_posterior, ("mode", "sample")),
        "hierarchy.goal_states": (cfg.hierarchy.goal_states, ("boundaries", "all")),
        "method": (cfg.method, tuple(METHODS)),
        "preset": (cfg.preset, tuple(PRESETS)),
    }
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ConfigError(f"config key '{key}' = {value!r} is not one of {', '.join(allowed)}")
    positive = {
        "world_model.deter": cfg.world_model.deter,
        "world_model.stoch": cfg.world_model.stoch,
        "world_model.classes": cfg.world_model.classes,
        "world_model.units": cfg.world_model.units,
        "world_model.context_size": cfg.world_model.context_size,
        "actor_critic.horizon": cfg.actor_critic.horizon,
        "train.batch_size": cfg.train.batch_size,
        "train.batch_length": cfg.train.batch_length,
        "env.num_envs": cfg.env.num_envs,
        "hierarchy.codes": cfg.hierarchy.codes,
        "etm.modes": cfg.etm.modes,
    }
    for key, value in positive.items():
        if value <= 0:
            raise ConfigError(f"config key '{key}' must be > 0, got {value}")
    if cfg.world_model.deter % cfg.world_model.gru_blocks:
        raise ConfigError(
            f"config key 'world_model.deter' = {cfg.world_model.deter} must be divisible by "
            f"world_model.gru_blocks = {cfg.world_model.gru_blocks}"
        )
    if not 0.0 <= cfg.world_model.coarse_return < 1.0:
        value = cfg.world_model.coarse_return
        raise ConfigError(f"config key 'world_model.coarse_return' must be in [0, 1), got {value}")
    if not 0.0 <= cfg.world_model.target_change_rate < 1.0:
        rate = cfg.world_model.target_change_rate
        raise ConfigError(
            f"config key 'world_model.target_change_rate' must be in [0, 1), got {rate}"
        )
    for key in (
        "sparse_warmup",
        "sparse_free",
        "gate_grad_after",
        "sparse_dual_lr",
    ):
        value = getattr(cfg.world_model, key)
        if value < 0:
            raise ConfigError(f"config key 'world_model.{key}' must be >= 0, got {value}")
    if cfg.actor_critic.repval < 0:
        value = cfg.actor_critic.repval
        raise ConfigError(f"config key 'actor_critic.repval' must be >= 0, got {value}")
    if cfg.actor_critic.imag_starts < 0:
        value = cfg.actor_critic.imag_starts
        raise ConfigError(
            f"config key 'actor_critic.imag_starts' must be 0 (all B x T states) or > 0, "
            f"got {value}"
        )
    for key in ("worker_entropy_target", "manager_entropy_target"):
        value = getattr(cfg.hierarchy, key)
        if not 0.0 <= value < 1.0:
            raise ConfigError(
                f"config key 'hierarchy.{key}' must be 0 (a fixed scale) or in (0, 1), got {value}"
            )
    if not 0.0 <= cfg.train.prefill_oracle_eps <= 1.0:
        value = cfg.train.prefill_oracle_eps
        raise ConfigError(f"config key 'train.prefill_oracle_eps' must be in [0, 1], got {value}")
    if not 0.0 <= cfg.train.oracle_fraction <= 1.0:
        value = cfg.train.oracle_fraction
        raise ConfigError(f"config key 'train.oracle_fraction' must be in [0, 1], got {value}")
    if not 0.0 <= cfg.etm.omega <= 1.0:
        raise ConfigError(f"config key 'etm.omega' must be in [0, 1], got {cfg.etm.omega}")
    if not 0.0 < cfg.actor_critic.gamma <= 1.0:
        gamma = cfg.actor_critic.gamma
        raise ConfigError(f"config key 'actor_critic.gamma' must be in (0, 1], got {gamma}")


def make_config(
    method: str = "gas_dreamerv3",
    preset: str = "cpu",
    overrides: dict[str, Any] | None = None,
) -> Config:
    """Defaults -> preset -> method -> overrides, validated."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (allowed: {', '.join(PRESETS)})")
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r} (allowed: {', '.join(METHODS)})")
    cfg = Config(method=method, preset=preset)
    apply_overrides(cfg, PRESETS[preset])
    apply_overrides(cfg, METHODS[method])
    if overrides:
        apply_overrides(cfg, overrides)
    _validate(cfg)
    return cfg


def to_dict(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


# Fields that saved configs (run directories, checkpoints) may still hold: (the value at which
# the field did nothing, the last commit that had it). Such a config loads with the field
# dropped; with any other value it needs that commit.
REMOVED_KEYS: dict[str, tuple[Any, str]] = {
    "world_model.coarse_effect": (0.0, "adbc8fd"),
}


def drop_removed_keys(data: dict[str, Any]) -> dict[str, Any]:
    """A saved config without the fields of REMOVED_KEYS that it held at their no-op value."""
    out = dict(data)
    for key, (noop, commit) in REMOVED_KEYS.items():
        section, name = key.split(".")
        node = out.get(section)
        if not isinstance(node, dict) or name not in node:
            continue
        if node[name] != noop:
            raise ConfigError(
                f"config key '{key}' = {node[name]!r} was removed after commit {commit}; "
                f"a run that used it loads with that commit (allowed here: absent or {noop!r})"
            )
        out[section] = {k: v for k, v in node.items() if k != name}
    return out


def from_dict(data: dict[str, Any]) -> Config:
    """Rebuild a config from `to_dict` output (e.g. a run directory's config.yaml)."""
    cfg = Config()
    data = drop_removed_keys(data)
    apply_overrides(cfg, data)
    if "runner" not in data.get("train", {}):  # configs written before the field existed
        cfg.train.runner = METHODS.get(cfg.method, {}).get("train", {}).get("runner", "dreamer")
    _validate(cfg)
    return cfg


def save_yaml(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))


def load_yaml(path: str | Path) -> Config:
    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a YAML mapping of config sections")
    return from_dict(data)


def diff(a: Config, b: Config) -> dict[str, tuple[Any, Any]]:
    """Keys whose values differ between two configs: {'world_model.deter': (256, 512)}."""
    out: dict[str, tuple[Any, Any]] = {}

    def walk(x: dict, y: dict, prefix: str) -> None:
        for key in sorted(set(x) | set(y)):
            vx, vy = x.get(key), y.get(key)
            if isinstance(vx, dict) and isinstance(vy, dict) and key != "kwargs":
                walk(vx, vy, f"{prefix}{key}.")
            elif vx != vy:
                out[f"{prefix}{key}"] = (vx, vy)

    walk(to_dict(a), to_dict(b), "")
    return out
