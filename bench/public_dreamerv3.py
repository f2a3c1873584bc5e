"""Seconds per update of the public sheeprl DreamerV3 at the configuration of train_throughput.py.

    /tmp/sheepvenv/bin/python bench/public_dreamerv3.py [--threads 2] [--updates 5] [--warmup 2]
        [--mlp-layers 2] [--omp-passive] [--flops]

Times sheeprl 0.8.4 (PyPI, https://github.com/Eclectic-Sheep/sheeprl) as a library, in the same
minutes as `bench/train_throughput.py`, on CPU: its models come from its own builder
(`sheeprl.algos.dreamer_v3.agent.build_agent`) and its config from its own hydra configs
(`compose` with the overrides of `overrides()`); one update is its own
`sheeprl.algos.dreamer_v3.dreamer_v3.train` (world model loss + backward + Adam step, then
imagination from all 16 x 64 posterior states, actor and critic losses + backward + steps)
after the target-critic EMA its training loop does before every `train` call, run under its
Lightning Fabric on CPU with precision 32-true. Nothing of sheeprl is copied here.

Setup (a separate venv: sheeprl must not enter the repo's environment). Pin torch first, to the
local CPU wheel the repo uses (any other version pulls a multi-GB CUDA build), and check with
`--dry-run` that installing sheeprl does not replace it:

    python -m venv /tmp/sheepvenv
    /tmp/sheepvenv/bin/pip install torch==2.13.0
    /tmp/sheepvenv/bin/pip install --dry-run sheeprl==0.8.4   # "Would install" must omit torch
    /tmp/sheepvenv/bin/pip install sheeprl==0.8.4

(or the downloaded wheel, /tmp/sheep/sheeprl-0.8.4-py3-none-any.whl, in place of
`sheeprl==0.8.4`; both resolve to the same packages.) sheeprl 0.8.4 asks for torch>=2.6,
lightning>=2.6.1, hydra-core 1.3, torchmetrics, gymnasium[classic-control] 1.x, tensorboard,
moviepy, opencv-python, rich, python-dotenv, numpy: all install from its own requirements with
torch 2.13.0+cpu kept.

Configuration. Ours (train_throughput.bench_config on the cpu preset, src/s2hwm/config.py):
batch 16 x 64, 3 x 64 x 64 uint8 images, 9 discrete actions, deter 256, hidden 256, units 256,
mlp_layers 2, stoch 32 x 32, CNN depth 16, horizon 15, fp32, 2 threads. sheeprl's closest
model size is `dreamer_v3_XS` (dense_units 256, recurrent_state_size 256, hidden_size 256,
mlp_layers 1, cnn_channels_multiplier 24); on top of it: cnn_channels_multiplier 16 and
mlp_layers 2 (ours; `--mlp-layers 1` gives sheeprl's XS default), see `overrides()`. The same
sizes and structure then: encoder 4 k4 s2 convs 16-32-64-128 + LayerNorm + SiLU (embedding
2048); decoder linear to 4 x 4 x 128 and 4 k4 s2 transposed convs; recurrent input layer
[z, a] -> 256 + LN + SiLU; prior and posterior 1 hidden layer of 256 + LN + SiLU -> 32 x 32
logits with 1% unimix; reward and critic 2 x 256 + LN + SiLU -> 255 twohot bins; continue and
actor 2 x 256 + LN + SiLU; KL dyn 0.5 / rep 0.1 / free nats 1; Adam (fused) with lr 1e-4 /
3e-5 / 3e-5, eps 1e-8 / 1e-5 / 1e-5, clipping 1000 / 100 / 100; REINFORCE actor for discrete
actions, entropy 3e-4; slow/target critic EMA 0.02 as a regulariser; return percentiles
5-95% with decay 0.99; gamma 0.997, lambda 0.95; fp32 (float32 matmul precision "highest").

Differences that remain (none can be set in sheeprl's config without changing its code):
- GRU: sheeprl's `LayerNormGRUCell` is one dense [x, h] -> 3 x 256 layer (recurrent weights
  256 x 768); ours is block-diagonal with 8 blocks (`world_model.gru_blocks`: recurrent weights
  8 x 32 x 96, 8x fewer). sheeprl has no block GRU.
- Decoder: sheeprl's linear layer from the latent state to the 4 x 4 x 128 maps has no
  LayerNorm + SiLU after it; ours has them.
- Initial state: sheeprl learns it (tanh of a parameter; its initial posterior is the prior's
  mode from it: DreamerV3); ours starts from zeros. Kept: sheeprl's DreamerV3 default, a few
  small ops per update (`algo.world_model.learnable_initial_recurrent_state=False` still
  computes the initial posterior with the transition model).
- Batch layout: sheeprl trains on time-major float32 tensors (images as floats 0-255, actions
  one-hot, rewards / terminated / is_first as [T, B, 1]), as its replay buffer samples them
  (`sample_batches`: `.float()`); ours reads uint8 images, int actions and bool flags. The
  data here are our `make_batch`'s (same generator and seed), converted so.
- sheeprl runs the actor twice on the imagined states (once to act in `imagine`, without
  autograd for discrete actions, once for the loss in `actor_loss`) and the critic on all
  H + 1 steps twice; ours keeps the rollout's actor outputs for the loss. That is its
  algorithm's implementation, not a setting.
- Metrics: sheeprl's train updates its torchmetrics aggregator (the one its training loop
  builds from `metric.aggregator`, log_level 1) and computes the posterior/prior entropies;
  ours returns detached metric tensors. Both as in a training run.
- Fabric wraps every module (`_FabricModule`: precision conversion of inputs and outputs).
- sheeprl's CLI would set `float32_matmul_precision=high` and `num_threads=1`; overridden here
  to "highest" (plain fp32, as ours) and `--threads`.

Measuring: as bench/README.md says for train_throughput.py, with 2 threads on this 2-core
machine while another job holds a core, OpenMP barrier stalls make wall times meaningless
(one smoke run here: 36 s/update at 2 threads with one core busy elsewhere, against 1.1 s for
a 4 x 64 batch minutes later). Compare both scripts in the same minutes, with `--threads 1`
(process CPU time) or `--omp-passive`, and write the load next to every figure.
"""

from __future__ import annotations

import os
import sys

if "--omp-passive" in sys.argv:
    # As in train_throughput.py: before the OpenMP runtime starts (importing torch).
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import gymnasium as gym  # noqa: E402
import hydra  # noqa: E402
import sheeprl  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from hydra import compose, initialize_config_module  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from sheeprl.algos.dreamer_v3.agent import build_agent  # noqa: E402
from sheeprl.algos.dreamer_v3.dreamer_v3 import train  # noqa: E402
from sheeprl.algos.dreamer_v3.utils import Moments  # noqa: E402
from sheeprl.utils.metric import MetricAggregator  # noqa: E402
from sheeprl.utils.utils import dotdict  # noqa: E402
from torch.distributions import Distribution  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

B, T, C, ACTIONS = 16, 64, 3, 9


def overrides(threads: int, mlp_layers: int) -> list[str]:
    """sheeprl hydra overrides: exp dreamer_v3 (batch 16 x 64) on model size XS, set to ours."""
    return [
        "exp=dreamer_v3",
        "algo=dreamer_v3_XS",  # closest size: dense 256, recurrent 256, hidden 256
        "env=dummy",  # no environment is made; only its screen_size (64) and num_envs are read
        "env.screen_size=64",
        "env.num_envs=1",
        "algo.cnn_keys.encoder=[rgb]",
        "algo.cnn_keys.decoder=[rgb]",
        "algo.mlp_keys.encoder=[]",
        "algo.mlp_keys.decoder=[]",
        "algo.per_rank_batch_size=16",
        "algo.per_rank_sequence_length=64",
        "algo.horizon=15",
        "algo.dense_units=256",  # ours: units (MLPs, heads, actor, critic) and hidden (GRU input)
        f"algo.mlp_layers={mlp_layers}",  # ours: 2 (cpu preset); sheeprl XS default: 1
        "algo.world_model.recurrent_model.recurrent_state_size=256",  # ours: deter
        "algo.world_model.transition_model.hidden_size=256",  # ours: hidden
        "algo.world_model.representation_model.hidden_size=256",  # ours: hidden
        "algo.world_model.stochastic_size=32",
        "algo.world_model.discrete_size=32",
        "algo.world_model.encoder.cnn_channels_multiplier=16",  # ours: cnn_depth
        "algo.compile.enabled=False",  # eager, as ours
        "fabric.accelerator=cpu",
        "fabric.devices=1",
        "fabric.precision=32-true",
        "float32_matmul_precision=highest",  # plain fp32 (sheeprl's default is "high")
        f"num_threads={threads}",
    ]


def sheeprl_config(over: list[str]) -> dotdict:
    """The composed config, resolved as sheeprl's CLI does (`sheeprl.cli.run`)."""
    with initialize_config_module(config_module="sheeprl.configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=over)
    return dotdict(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True))


def make_batch(device: torch.device) -> dict[str, torch.Tensor]:
    """train_throughput.make_batch(16, 64, 3, 9) (same generator, same draws), converted to
    what sheeprl's replay buffer gives `train`: time-major float32 [T, B, ...], one-hot actions."""
    g = torch.Generator().manual_seed(0)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_terminal = torch.rand(B, T, generator=g) < 0.01
    obs = torch.randint(0, 256, (B, T, C, 64, 64), dtype=torch.uint8, generator=g)
    action = torch.randint(0, ACTIONS, (B, T), generator=g)
    reward = (torch.rand(B, T, generator=g) < 0.05).float()

    def tm(x: torch.Tensor) -> torch.Tensor:  # [B, T, ...] -> [T, B, ...] float32
        return x.transpose(0, 1).float().contiguous().to(device)

    return {
        "rgb": tm(obs),
        "actions": tm(F.one_hot(action, ACTIONS)),
        "rewards": tm(reward).unsqueeze(-1),
        "terminated": tm(is_terminal).unsqueeze(-1),
        "truncated": torch.zeros(T, B, 1, device=device),
        "is_first": tm(is_first).unsqueeze(-1),
    }


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def bench(fabric, cfg: dotdict, args: argparse.Namespace) -> None:
    fabric.seed_everything(cfg.seed)
    obs_space = gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (C, 64, 64), "uint8")})
    actions_dim, is_continuous = (ACTIONS,), False
    world_model, actor, critic, target_critic, _player = build_agent(
        fabric, actions_dim, is_continuous, cfg, obs_space
    )
    # Optimizers, moments and aggregator as sheeprl.algos.dreamer_v3.dreamer_v3.main builds them.
    world_optimizer = hydra.utils.instantiate(
        cfg.algo.world_model.optimizer, params=world_model.parameters(), _convert_="all"
    )
    actor_optimizer = hydra.utils.instantiate(
        cfg.algo.actor.optimizer, params=actor.parameters(), _convert_="all"
    )
    critic_optimizer = hydra.utils.instantiate(
        cfg.algo.critic.optimizer, params=critic.parameters(), _convert_="all"
    )
    world_optimizer, actor_optimizer, critic_optimizer = fabric.setup_optimizers(
        world_optimizer, actor_optimizer, critic_optimizer
    )
    m = cfg.algo.actor.moments
    moments = Moments(m.decay, m.max, m.percentile.low, m.percentile.high)
    aggregator = None
    if not MetricAggregator.disabled:
        aggregator = hydra.utils.instantiate(cfg.metric.aggregator, _convert_="all").to(
            fabric.device
        )
    batch = make_batch(fabric.device)
    steps = 0

    def update() -> None:
        nonlocal steps
        # The target-critic EMA of sheeprl's training loop, before every `train` call
        # (algo.critic.per_rank_target_network_update_freq = 1; tau 1 at the first step).
        if steps % cfg.algo.critic.per_rank_target_network_update_freq == 0:
            tau = 1 if steps == 0 else cfg.algo.critic.tau
            for cp, tcp in zip(critic.module.parameters(), target_critic.parameters()):
                tcp.data.copy_(tau * cp.data + (1 - tau) * tcp.data)
        train(
            fabric,
            world_model,
            actor,
            critic,
            target_critic,
            world_optimizer,
            actor_optimizer,
            critic_optimizer,
            batch,
            aggregator,
            cfg,
            is_continuous,
            actions_dim,
            moments,
        )
        steps += 1

    omp = os.environ.get("OMP_WAIT_POLICY", "default")
    print(
        f"sheeprl {sheeprl.__version__}, torch {torch.__version__}, threads "
        f"{torch.get_num_threads()}, device {fabric.device}, precision {cfg.fabric.precision}, "
        f"float32 matmul {torch.get_float32_matmul_precision()}, OMP_WAIT_POLICY {omp}"
    )
    print(
        f"params: world model {n_params(world_model) / 1e6:.2f} M, actor "
        f"{n_params(actor) / 1e6:.2f} M, critic {n_params(critic) / 1e6:.2f} M "
        f"(mlp_layers {cfg.algo.mlp_layers}, dense_units {cfg.algo.dense_units})"
    )
    print(f"before: {load()}")
    for _ in range(args.warmup):
        update()
    times, cpu = [], []
    for _ in range(args.updates):
        t, c = time.perf_counter(), time.process_time()
        update()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    med, best = statistics.median(times), min(times)
    print(f"after: {load()}")
    print(
        f"sheeprl dreamer_v3 fp32: {med:.3f} s/update median, {best:.3f} best "
        f"({args.updates} updates: {' '.join(f'{x:.3f}' for x in times)})"
    )
    print(f"process CPU time: {statistics.median(cpu):.3f} s/update median, {min(cpu):.3f} best")
    if args.flops:
        with FlopCounterMode(display=False) as counter:
            update()
        flops = counter.get_total_flops()
        print(
            f"FLOPs per update: {flops / 1e9:.1f} GFLOP -> {flops / best / 1e9:.0f} GFLOP/s "
            "at the best time"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument(
        "--mlp-layers", type=int, default=2, help="2: ours (cpu preset); 1: sheeprl's XS default"
    )
    p.add_argument("--flops", action="store_true", help="count the FLOPs of one more update")
    p.add_argument(
        "--omp-passive", action="store_true", help="OMP_WAIT_POLICY=PASSIVE (shared machines)"
    )
    args = p.parse_args()
    if args.updates < 1:
        p.error("--updates must be >= 1")

    cfg = sheeprl_config(overrides(args.threads, args.mlp_layers))
    # What sheeprl.cli.run_algorithm sets before launching the algorithm.
    torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision(cfg.float32_matmul_precision)
    Distribution.set_default_validate_args(cfg.distribution.validate_args)
    MetricAggregator.disabled = cfg.metric.log_level == 0 or len(cfg.metric.aggregator.metrics) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Fabric's notes on the CPU / single-device setup
        fabric = hydra.utils.instantiate(cfg.fabric, _convert_="all")
    fabric.launch(bench, cfg, args)


if __name__ == "__main__":
    main()
