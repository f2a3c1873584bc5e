"""Shared fixtures for the CPU kernel tests: an extension spy, thread counts, the conv stacks."""

from __future__ import annotations

import pytest
import torch

from s2hwm.nets import fused
from s2hwm.nets.layers import ConvDecoder, ConvEncoder


@pytest.fixture
def spy_extension(monkeypatch):
    """watch(name, key) -> calls: from then on `fused.extension()` runs kernel `name` as
    before and appends key(*args) of each call to calls."""
    ext = fused.extension()
    watched: dict[str, tuple] = {}

    class Spy:
        def __getattr__(self, attr):
            fn = getattr(ext, attr)
            if attr not in watched:
                return fn
            key, calls = watched[attr]
            return lambda *a: calls.append(key(*a)) or fn(*a)

    monkeypatch.setattr(fused, "extension", lambda: Spy())

    def watch(name, key):
        calls: list = []
        watched[name] = (key, calls)
        return calls

    return watch


@pytest.fixture
def with_threads():
    """run(n, fn) -> fn() with n intra-op threads (the count restored after)."""
    threads = torch.get_num_threads()

    def run(n, fn):
        try:
            torch.set_num_threads(n)
            return fn()
        finally:
            torch.set_num_threads(threads)

    return run


@pytest.fixture
def conv_stack_grads():
    """run(n) -> (loss, parameter gradients) of a depth-16 ConvEncoder(3) and ConvDecoder
    (64 -> 3 channels) under CPU bf16 autocast on n random images: the same modules and inputs
    at every call with the same n."""
    torch.manual_seed(3)
    enc, dec = ConvEncoder(3, 16), ConvDecoder(64, 3, 16)

    def run(n):
        g = torch.Generator().manual_seed(n)
        obs = torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8, generator=g)
        feat = torch.randn(n, 64, generator=g)
        enc.zero_grad(set_to_none=True)
        dec.zero_grad(set_to_none=True)
        with torch.autocast("cpu", torch.bfloat16):
            loss = enc(obs).float().square().mean() + dec(feat).float().square().mean()
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in (*enc.parameters(), *dec.parameters())]

    return run
