"""Before / after of the session-6 CPU fast paths in one process, alternating per update.

    python bench/fast_paths_ab.py [--precision bf16|fp32] [--threads 2] [--pairs 10]
        [--paths all|P1,P2,...] [--method gas_dreamerv3]

This machine's speed drifts by up to 1.5x within minutes (bench/README.md), more than these
changes; runs minutes apart cannot compare them. Here each pair of updates runs the same
agent and batch once with the paths off (A: the code before them) and once on (B), in
alternating order, so both see the same machine phase; the paired ratio B / A is the figure.
The paths (all on by default in the package):
- norm_act: MLP / RSSM LayerNorm + SiLU through the fused kernel from 1024 rows (Norm.act);
- phases: the decoder's last transposed conv as a phase conv + phase-layout image loss;
- pixels: the image target and bf16 encoder input in one pass (fused.pixels_time_major);
- patch_grad: bf16 weight gradients of the conv stacks' 4x4 side as one GEMM (nets/patch_grad);
- simd_ln (session 7): the fused LayerNorm + SiLU kernels' AVX-512 row blocks
  (nets/csrc/ln_act_avx512.h) vs their scalar loops;
- sampler (session 7): imagination's prior sample written into the feature buffer by one
  kernel (fused.unimix_cdf_onehot) vs softmax, unimix, cumsum, compare, count and scatter;
- observe_loop (session 7): the posterior loop as one C++ autograd node
  (world_model/observe_loop.py) vs the Python loop;
- onehot_bf16 (session 7): under bf16, first layers on one-hot z (sparse_linear) as one
  gather-sum + bias + product kernel with a bf16 output (fused.onehot_linear_bf16) vs
  embedding_bag, fp32 + bf16 adds and casts;
- gru_update (session 7): imagination's GRU gates and update (no context) as one kernel
  (fused.gru_update) vs the ATen ops;
- table_cache (session 8): the tables (transposes, bf16 or fp32) of one-hot first-layer
  weights reused while the weights are unchanged (fused.bf16_table, fused.weight_table) vs a
  copy per call;
- rest_linear (session 8): under bf16, a first layer whose one weight spans [z, rest] as one
  autograd node (fused.onehot_rest_linear_bf16: one [O, Z + R] weight gradient instead of two
  zero-padded slice gradients and their sum, the rest's bf16 weights cached) vs
  onehot_linear_bf16 + F.linear;
- encoder_s2d (session 8): under bf16, the encoder's input as 2 x 2 blocks of the padded
  image written by the pixels kernel, its first conv as a k2 s1 conv on them
  (layers.space_to_depth) vs oneDNN's k4 s2 conv on 3 channels;
- onehot_node (session 8): fp32 one-hot first layers with one weight over [z, rest] as one
  autograd node (layers.ONEHOT_REST_NODE: the same calls, one [O, Z + R] weight gradient,
  in-place adds; bit for bit the general path) vs the general path;
- feat_view (session 8): the flat actor reads imagination's feature buffer in place
  (imagine(policy_copies=True), copying only the fp32 deter part its graph keeps) vs a copy
  of the whole feature row per step;
- decoder_onehot (session 9): fp32: the image decoder's first layer reads z by its one-hot
  indices (layers.onehot_prefix_linear: gather-sum forward, row-addition weight gradient, the
  dense input gradient g W) vs the dense [N, F] x [F, 2048] layer;
- heads_onehot (session 9): fp32, without context: the same for the world-model loss's reward
  and continue heads;
- phase_sse (session 10): the image decoder's last layer (the phase conv), the image loss and
  their gradients as one AVX-512 kernel (fused.phase_conv_sse) vs the oneDNN conv, the loss
  kernel and the conv's backward;
- deconv16 (session 10): fp32: the k4 s2 p1 transposed conv to 16 channels (the decoder's
  32 -> 16 layer, the encoder's 16 -> 32 conv's input gradient) by an AVX-512 kernel
  (nets/deconv16.py) vs oneDNN;
- deconv_amx (session 11): bf16: the conv stacks' transposed convs (the decoder's forward,
  the encoder's input gradients) as AMX tile GEMMs (nets/deconv_amx.py) vs oneDNN;
- wgrad_amx (session 12): bf16: the conv stacks' k4 s2 p1 weight gradients as AMX tile GEMMs
  over 32 images per position (nets/wgrad_amx.py) vs oneDNN and the patch GEMM;
- conv_amx (session 12): bf16: the conv stacks' k4 s2 p1 convs (the encoder's forward, the
  decoder's input gradients) as AMX tile GEMMs (nets/conv_amx.py) vs oneDNN;
- loop_amx (session 12): bf16: the C++ posterior loop's per-step products as AMX tiles on
  bf16-rounded operands (world_model/observe_loop.AMX_STEPS, csrc/gemm16_amx.h) vs ATen's
  fp32 GEMMs;
- action_sampler (session 11): the flat agents' imagination action sample as one kernel pass
  (agents/flat.sample_action) vs unimix_probs + cdf_sample's ATen ops;
- batched_actor (session 11): bf16: the flat actor acts without autograd at each imagination
  step and runs once with autograd over all H N states for the loss, vs per step with autograd;
- fp32_norms (session 9): fp32 LayerNorm + SiLU of the flat actor-critic's loss and
  imagination (>= 1024 rows) as the fused kernel (layers.fused_fp32_norms) vs ATen's two ops.
Not switchable here (no alternative code path kept): the posterior loop's row loops (its
first version ran ATen ops), the single bf16 cast of h_t per imagination step (bitwise the
same rollout).
"all" is every path (session 6's "all" was the first four).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from s2hwm.agents import flat, make_agent  # noqa: E402
from s2hwm.nets import (  # noqa: E402
    conv_amx,
    deconv16,
    deconv_amx,
    fused,
    layers,
    patch_grad,
    wgrad_amx,
)
from s2hwm.nets.distributions import cdf_sample, unimix_probs  # noqa: E402
from s2hwm.world_model import heads, observe_loop  # noqa: E402
from s2hwm.world_model.world_model import WorldModel  # noqa: E402
from train_throughput import bench_config, make_batch  # noqa: E402

ON = {
    "norm_act": (layers, "FUSE_MIN_ROWS", layers.FUSE_MIN_ROWS),
    "phases": (heads, "can_fuse_phases", fused.can_fuse_phases),
    "pixels": (heads, "pixels_time_major", heads.pixels_time_major),
    "patch_grad": (patch_grad, "applies", patch_grad.applies),
    "sampler": (fused, "unimix_cdf_onehot", fused.unimix_cdf_onehot),
    "observe_loop": (observe_loop, "applies", observe_loop.applies),
    "onehot_bf16": (fused, "onehot_linear_bf16", fused.onehot_linear_bf16),
    "gru_update": (fused, "gru_update", fused.gru_update),
    "table_cache": (fused, "CACHE_TABLES", True),
    "rest_linear": (fused, "onehot_rest_linear_bf16", fused.onehot_rest_linear_bf16),
    "encoder_s2d": (heads, "ENCODER_S2D", True),
    "onehot_node": (layers, "ONEHOT_REST_NODE", True),
    "decoder_onehot": (heads, "DECODER_ONEHOT", True),
    "heads_onehot": (heads, "HEADS_ONEHOT", True),
    "phase_sse": (heads, "PHASE_SSE", True),
    "deconv16": (deconv16, "ENABLED", True),
    "deconv_amx": (deconv_amx, "ENABLED", True),
    "wgrad_amx": (wgrad_amx, "ENABLED", True),
    "conv_amx": (conv_amx, "ENABLED", True),
    "loop_amx": (observe_loop, "AMX_STEPS", True),
    "action_sampler": (flat, "sample_action", flat.sample_action),
    "batched_actor": (flat, "BATCHED_ACTOR", True),
}
OFF = {
    "norm_act": 10**12,
    "phases": lambda target: False,
    "pixels": lambda obs, bf16: None,
    "patch_grad": lambda x: False,
    "sampler": lambda *args: False,
    "observe_loop": lambda *args: False,
    "onehot_bf16": lambda *args: None,
    "gru_update": lambda *args: None,
    "table_cache": False,
    "rest_linear": lambda *args: None,
    "encoder_s2d": False,
    "onehot_node": False,
    "decoder_onehot": False,
    "heads_onehot": False,
    "phase_sse": False,
    "deconv16": False,
    "deconv_amx": False,
    "wgrad_amx": False,
    "conv_amx": False,
    "loop_amx": False,
    "action_sampler": lambda logits, unimix: cdf_sample(
        unimix_probs(logits, unimix), torch.rand(logits.shape[0], device=logits.device)
    ),
    "batched_actor": False,
}


PATHS = (*ON, "simd_ln", "feat_view", "fp32_norms")
_IMAGINE = WorldModel.imagine


def _imagine_with_copies(self, *args, policy_copies=False, **kw):
    return _IMAGINE(self, *args, policy_copies=False, **kw)


def switch(paths: list[str], on: bool) -> None:
    for name in paths:
        if name == "simd_ln":
            fused.extension().set_simd(on)
            continue
        if name == "fp32_norms":
            flat.fused_fp32_norms = layers.fused_fp32_norms if on else contextlib.nullcontext
            continue
        if name == "feat_view":
            WorldModel.imagine = _IMAGINE if on else _imagine_with_copies
            continue
        module, attr, value = ON[name]
        setattr(module, attr, value if on else OFF[name])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", default="gas_dreamerv3")
    p.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--pairs", type=int, default=10)
    p.add_argument("--paths", default="all", help="all, or a comma list of: " + ", ".join(PATHS))
    args = p.parse_args()
    paths = list(PATHS) if args.paths == "all" else args.paths.split(",")
    unknown = sorted(set(paths) - set(PATHS))
    if unknown:
        raise SystemExit(f"--paths: unknown {unknown}; allowed: all or {', '.join(PATHS)}")
    if "simd_ln" in paths and not fused.extension().has_simd:
        raise SystemExit("simd_ln: the extension was built without AVX-512 on this machine")

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = bench_config(args.method, "cpu", args.precision)
    agent = make_agent(cfg, gym.spaces.Box(0, 255, (3, 64, 64), "uint8"), gym.spaces.Discrete(9))
    batch = make_batch(16, 64, 3, 9, "cpu")
    for on in (False, True):  # warm-up of both variants (extension build, allocator)
        switch(paths, on)
        agent.train_step(batch)
        agent.train_step(batch)
    times: dict[bool, list[float]] = {False: [], True: []}
    load0 = os.getloadavg()[0]
    for i in range(args.pairs):
        for on in (False, True) if i % 2 == 0 else (True, False):
            switch(paths, on)
            t = time.perf_counter()
            agent.train_step(batch)
            times[on].append(time.perf_counter() - t)
    switch(paths, True)
    print(
        f"{args.method} {args.precision}, {args.threads} threads, paths {'+'.join(paths)}, "
        f"load {load0:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    for on, name in ((False, "A (off)"), (True, "B (on) ")):
        v = times[on]
        print(
            f"  {name}: median {statistics.median(v):.3f} s, best {min(v):.3f} s  "
            + " ".join(f"{x:.2f}" for x in v)
        )
    ratios = [b / a for a, b in zip(times[False], times[True])]
    print(
        f"  paired ratio B / A: median {statistics.median(ratios):.3f} "
        f"(range {min(ratios):.3f}-{max(ratios):.3f})"
    )


if __name__ == "__main__":
    main()
