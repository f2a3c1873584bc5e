"""Seconds per agent update (world model + actor-critic) on synthetic data.

    python bench/train_throughput.py [--method gas_dreamerv3] [--precision fp32|bf16]
        [--threads 2] [--updates 5] [--device cpu] [--profile] [--preset issue|paper|cpu|debug]

Default sizes (bench/README.md): batch 16 x 64, 3 x 64 x 64 uint8 images, 9 discrete actions,
deter 256, hidden 256, units 256, stoch 32 x 32, CNN depth 16, horizon 15. Prints the load
average, the measured 2048^3 matmul peak, seconds per update, the FLOPs of one update
(torch.utils.flop_counter) and the fraction of the matmul peak reached. `--preset paper
--device cuda` times the paper preset as it is (its bf16, its sizes; batch and length still
from --batch / --length), the issue's GPU point.
"""

from __future__ import annotations

import os
import sys

if "--omp-passive" in sys.argv:
    # Must precede the OpenMP runtime's start (importing torch): idle threads sleep instead of
    # spinning, which avoids the barrier stalls of 2 threads on a core shared with other jobs.
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from s2hwm.agents import make_agent  # noqa: E402
from s2hwm.config import make_config  # noqa: E402


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def matmul_peak(dtype: torch.dtype, device: str, n: int = 2048, reps: int = 5) -> float:
    """Best-of-reps GFLOP/s of an n^3 matmul."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def make_batch(B: int, T: int, channels: int, actions: int, device: str) -> dict:
    g = torch.Generator().manual_seed(0)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_terminal = torch.rand(B, T, generator=g) < 0.01
    batch = {
        "obs": torch.randint(0, 256, (B, T, channels, 64, 64), dtype=torch.uint8, generator=g),
        "action": torch.randint(0, actions, (B, T), generator=g),
        "reward": (torch.rand(B, T, generator=g) < 0.05).float(),
        "is_first": is_first,
        "is_terminal": is_terminal,
    }
    return {k: v.to(device) for k, v in batch.items()}


def bench_config(method: str, device: str, precision: str, hierarchy_horizon: int = 15):
    """The issue's configuration on the cpu preset: deter/hidden/units 256, stoch 32 x 32, CNN
    depth 16, horizon 15. That is horizon 15 for every method; S²-HWM's own default is
    Director's 16 (docs/design.md §5), which hierarchy_horizon=16 measures."""
    over = {
        "world_model": {
            "deter": 256,
            "hidden": 256,
            "units": 256,
            "stoch": 32,
            "classes": 32,
            "cnn_depth": 16,
        },
        "actor_critic": {"horizon": 15},
        "hierarchy": {"horizon": hierarchy_horizon},
        "train": {"device": device, "precision": precision},
    }
    return make_config(method, "cpu", over)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", default="gas_dreamerv3")
    p.add_argument(
        "--preset",
        default="issue",
        choices=["issue", "debug", "cpu", "paper"],
        help="issue: the issue-3 configuration (bench_config); else that preset as it is",
    )
    p.add_argument(
        "--precision",
        default=None,
        choices=["fp32", "bf16"],
        help="default: fp32 for --preset issue, else the preset's own",
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--length", type=int, default=64)
    p.add_argument("--hierarchy-horizon", type=int, default=15, help="s2hwm imagination horizon")
    p.add_argument("--profile", action="store_true", help="print a torch.profiler op table")
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP count")
    p.add_argument("--compile", action="store_true", help="train.compile: torch.compile the nets")
    p.add_argument(
        "--omp-passive", action="store_true", help="OMP_WAIT_POLICY=PASSIVE (shared machines)"
    )
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.preset == "issue":
        args.precision = args.precision or "fp32"
        cfg = bench_config(args.method, args.device, args.precision, args.hierarchy_horizon)
    else:  # e.g. the paper preset on a GPU: --preset paper --device cuda
        train = {"device": args.device}
        if args.precision:
            train["precision"] = args.precision
        cfg = make_config(args.method, args.preset, {"train": train})
        args.precision = cfg.train.precision
    cfg.train.compile = args.compile
    print(f"preset {args.preset}, precision {args.precision}, compile {args.compile}")
    obs_space = gym.spaces.Box(0, 255, (3, 64, 64), "uint8")
    act_space = gym.spaces.Discrete(9)
    agent = make_agent(cfg, obs_space, act_space)
    batch = make_batch(args.batch, args.length, 3, 9, args.device)
    omp = os.environ.get("OMP_WAIT_POLICY", "default")
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {args.device}, "
        f"OMP_WAIT_POLICY {omp}"
    )
    print(f"before: {load()}")
    peak32 = matmul_peak(torch.float32, args.device)
    print(f"matmul 2048^3 peak: fp32 {peak32:.0f} GFLOP/s")
    peak16 = None
    if args.precision == "bf16":  # 1024^3, bounded: CPUs without bf16 units take minutes at 2048
        peak16 = matmul_peak(torch.bfloat16, args.device, n=1024, reps=2)
        print(f"matmul 1024^3 peak: bf16 {peak16:.0f} GFLOP/s")
    if args.compile:
        t = time.perf_counter()
        agent.train_step(batch)
        print(f"compile (first update): {time.perf_counter() - t:.1f} s")

    for _ in range(args.warmup):
        agent.train_step(batch)
    times, cpu = [], []
    for _ in range(args.updates):
        _sync(args.device)
        t, c = time.perf_counter(), time.process_time()
        agent.train_step(batch)
        _sync(args.device)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    med, best = statistics.median(times), min(times)
    print(f"after: {load()}")
    print(
        f"{args.method} {args.precision}: {med:.3f} s/update median, {best:.3f} best "
        f"({args.updates} updates: {' '.join(f'{x:.3f}' for x in times)})"
    )
    # CPU seconds of this process per update: with --threads 1 it is the compute time even
    # when other jobs share the cores (wall time then also counts waiting for a core).
    print(f"process CPU time: {statistics.median(cpu):.3f} s/update median, {min(cpu):.3f} best")
    if not args.no_flops:
        counter = FlopCounterMode(display=False)
        with counter:
            agent.train_step(batch)
        flops = counter.get_total_flops()
        peak = peak16 if args.precision == "bf16" else peak32
        rate = flops / best / 1e9
        print(
            f"FLOPs per update: {flops / 1e9:.1f} GFLOP -> {rate:.0f} GFLOP/s at the best time "
            f"= {rate / peak:.0%} of the {args.precision} matmul peak"
        )
        if hasattr(agent, "ac"):  # flat agents (the hierarchical one has other phases)
            wm_flops, ac_flops = phase_flops(agent, batch)
            print(
                f"  world model (loss + backward) {wm_flops / 1e9:.1f} GFLOP, "
                f"actor-critic (imagination + losses + backward) {ac_flops / 1e9:.1f} GFLOP"
            )
    if args.profile:
        profile_update(agent, batch)


def phase_flops(agent, batch) -> tuple[int, int]:
    """FLOPs of the two halves of an update, run as train_step runs them (no optimiser step)."""
    B, T = batch["is_first"].shape
    with FlopCounterMode(display=False) as wm_counter:
        with agent.autocast():
            post, _, _, loss = agent.wm.loss(batch)
        loss.backward()
    start = {k: v.detach().reshape(B * T, *v.shape[2:]) for k, v in post.items()}
    cont = 1.0 - batch["is_terminal"].reshape(B * T).float()
    with FlopCounterMode(display=False) as ac_counter:
        with agent.autocast():
            actor_loss, critic_loss, _, _ = agent.ac.loss(agent.wm, start, cont)
        (actor_loss + critic_loss).backward()
    agent.zero_grad(set_to_none=True)
    return wm_counter.get_total_flops(), ac_counter.get_total_flops()


CATEGORIES = (  # (category, substrings of aten op names), first match wins
    ("conv", ("conv",)),
    ("matmul", ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::linear")),
    ("layer norm", ("layer_norm",)),
    ("activations", ("silu", "elu", "tanh", "sigmoid", "relu")),
    ("softmax/log/exp", ("softmax", "aten::log", "aten::exp", "cumsum")),
    ("copies/casts", ("copy_", "aten::cat", "aten::stack", "aten::clone", "aten::to", "pad")),
    ("random", ("uniform_", "normal_")),
    ("optimiser", ("adam", "foreach", "norm")),
)


def profile_update(agent, batch) -> None:
    """Self CPU time of one update by op category, then the top ops."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        agent.train_step(batch)
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events)
    shares: dict[str, float] = {}
    for e in events:
        cat = next(
            (c for c, subs in CATEGORIES if any(s in e.key for s in subs)), "other elementwise"
        )
        shares[cat] = shares.get(cat, 0.0) + e.self_cpu_time_total
    calls = sum(e.count for e in events)
    print(f"profile: {total / 1e6:.3f} s of aten self time in {calls} aten op calls")
    for cat, t in sorted(shares.items(), key=lambda kv: -kv[1]):
        print(f"  {cat:18s} {t / 1e6:7.3f} s  {t / total:5.1%}")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
