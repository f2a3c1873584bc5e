"""The control flow of a run off the CPU (`--device cuda`), emulated on the CPU.

No GPU has been available to this project's tests. On a GPU none of the C++ kernels runs
(each checks for a CPU tensor), and neither do the CPU-only bf16 and one-hot paths
(`layers.bf16_autocast` and `layers.onehot_prefix_applies` are False off the CPU). Here the
extension is switched off and those two conditions are forced False. What remains is the
ATen code a CUDA run executes, with autocast on where bf16 is asked for. Every method's agent
must then train and act with finite results. The updates and acting run under
`torch.device("meta")`: a tensor made without a device (on a GPU: a CPU tensor among CUDA ones)
becomes a meta tensor there and fails the step. Dropping `device=` from imagination's noise or
its index offsets fails every case.

This found a real bug: under bf16 autocast without the bf16 kernels, the fp32 one-hot node
(`layers._OneHotRestLinear`) ran, and its backward multiplied bf16 by fp32 operands.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from test_flat_agent import DISC, IMG, VEC, batch  # tests/agents is on sys.path (pytest)

import s2hwm.agents.hierarchy  # noqa: F401  (imported lazily by make_agent: patched below too)
from s2hwm.agents import make_agent
from s2hwm.config import make_config
from s2hwm.nets import fused, layers


@pytest.fixture
def off_cpu_paths(monkeypatch):
    monkeypatch.setattr(fused, "_EXT", None)
    monkeypatch.setattr(fused, "_TRIED", True)
    # every s2hwm module that imported one of the two conditions (all imported above)
    cpu_only = (layers.bf16_autocast, layers.onehot_prefix_applies)
    patched = set()
    for name, module in list(sys.modules.items()):
        if name == "s2hwm" or name.startswith("s2hwm."):
            for attr, value in list(vars(module).items()):
                if any(value is f for f in cpu_only):
                    monkeypatch.setattr(module, attr, lambda x: False)
                    patched.add(f"{name}.{attr}")
    assert {
        "s2hwm.world_model.rssm.bf16_autocast",
        "s2hwm.agents.flat.bf16_autocast",
        "s2hwm.world_model.world_model.onehot_prefix_applies",
    } <= patched
    assert fused.extension() is None


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize(
    "method, obs",
    [("gas_dreamerv3", IMG), ("s2hwm_flat", IMG), ("dreamerv2", VEC), ("s2hwm", IMG)],
)
def test_train_and_act_without_the_cpu_paths(method, obs, precision, off_cpu_paths):
    torch.manual_seed(0)
    over = {"actor_critic": {"horizon": 4}, "train": {"precision": precision}}
    agent = make_agent(make_config(method, "debug", over), obs, DISC)
    # Factory calls without a device would make meta tensors here, which fail when they meet
    # the agent's tensors: on a GPU they would be CPU tensors meeting CUDA ones.
    batches = [batch(obs, DISC, seed=step) for step in range(2)]
    with torch.device("meta"):
        for b in batches:
            metrics = agent.train_step(b)
            assert metrics, method
            bad = {k: v for k, v in metrics.items() if not np.isfinite(v)}
            assert not bad, bad
        shape = (2, *obs.shape)
        o = np.zeros(shape, obs.dtype)
        action, state, _ = agent.policy(o, np.array([True, True]), None, mode="train")
        action, _, _ = agent.policy(o, np.array([False, False]), state, mode="eval")
    assert np.asarray(action).shape == (2,)
    assert all(torch.isfinite(p).all() for p in agent.parameters())


@pytest.mark.parametrize("method", ["gas_dreamerv3", "s2hwm"])
def test_paper_preset_update_without_the_cpu_paths(method, off_cpu_paths):
    """The `paper` preset's sizes (deter 2048, 16 classes, 3-layer MLPs, CNN depth 32) with its
    bf16 autocast, on the CPU (the preset's device is cuda) with the off-CPU control flow."""
    torch.manual_seed(0)
    over = {"actor_critic": {"horizon": 3}, "train": {"device": "cpu"}}
    if method == "s2hwm":
        over["hierarchy"] = {"horizon": 3}
    cfg = make_config(method, "paper", over)
    assert cfg.train.precision == "bf16" and cfg.world_model.deter == 2048
    agent = make_agent(cfg, IMG, DISC)
    b = batch(IMG, DISC, B=2, T=4)
    with torch.device("meta"):  # as above
        metrics = agent.train_step(b)
    bad = {k: v for k, v in metrics.items() if not np.isfinite(v)}
    assert metrics and not bad, bad
