"""Checkpoints: atomic writes, weights_only loading, corrupt files, RNG round trips."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from s2hwm.training.checkpoint import (
    CheckpointError,
    Checkpoints,
    global_rng_states,
    load_checkpoint,
    set_global_rng_states,
)
from s2hwm.training.replay import rng_state, set_rng_state


def _data(step):
    return {"counters": {"env_steps": step}, "w": torch.arange(3.0) * step}


def test_save_load_latest_and_pruning(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=2)
    for step in (10, 20, 30):
        ckpts.save(_data(step), step)
    assert ckpts.steps() == [20, 30]
    assert (tmp_path / "latest").read_text().strip() == "ckpt_0000000030.pt"
    data, path = ckpts.load_latest()
    assert path.name == "ckpt_0000000030.pt"
    torch.testing.assert_close(data["w"], torch.arange(3.0) * 30)
    assert not list(tmp_path.glob(".*tmp"))  # no temp files left behind


def test_protected_checkpoints_survive_pruning(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=1)
    ckpts.save(_data(10), 10)
    ckpts.save(_data(20), 20, protect={10})
    assert ckpts.steps() == [10, 20]


def test_corrupt_checkpoint_names_the_file(tmp_path):
    path = tmp_path / "ckpt_0000000005.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="ckpt_0000000005.pt"):
        load_checkpoint(path)


def test_unreadable_latest_falls_back_to_previous(tmp_path):
    ckpts = Checkpoints(tmp_path, keep=3)
    ckpts.save(_data(10), 10)
    ckpts.save(_data(20), 20)
    ckpts.path(20).write_bytes(b"\x00" * 100)  # e.g. a damaged disk block
    with pytest.warns(UserWarning, match="ckpt_0000000020.pt"):
        data, path = ckpts.load_latest()
    assert data["counters"]["env_steps"] == 10 and path == ckpts.path(10)
    ckpts.path(10).write_bytes(b"junk")
    with pytest.warns(UserWarning), pytest.raises(CheckpointError, match="no readable"):
        ckpts.load_latest()


def test_rng_states_round_trip_through_weights_only_load(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)  # noqa: NPY002
    random.seed(3)
    gen = np.random.default_rng(4)
    ckpts = Checkpoints(tmp_path)
    ckpts.save({"counters": {}, "rng": global_rng_states(), "gen": rng_state(gen)}, 1)
    expected = (torch.rand(3), np.random.rand(3), random.random(), gen.random(3))  # noqa: NPY002
    data, _ = ckpts.load_latest()
    set_global_rng_states(data["rng"])
    set_rng_state(gen, data["gen"])
    got = (torch.rand(3), np.random.rand(3), random.random(), gen.random(3))  # noqa: NPY002
    torch.testing.assert_close(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert got[2] == expected[2]
    np.testing.assert_array_equal(got[3], expected[3])


def test_damaged_latest_pointer_falls_back_to_newest_file(tmp_path):
    ckpts = Checkpoints(tmp_path)
    ckpts.save(_data(10), 10)
    ckpts.save(_data(20), 20)
    (tmp_path / "latest").write_bytes(b"\xff\xfe garbage")
    assert ckpts.latest_path() == ckpts.path(20)
