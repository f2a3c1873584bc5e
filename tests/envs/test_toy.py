"""The toy tasks used by other parts' learning tests."""

from __future__ import annotations

import numpy as np
import pytest

from s2hwm.envs.toy import Corridor, KeyDoor


def test_corridor_reward_only_at_far_end():
    env = Corridor(length=6)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.argmax() == 0
    total = 0.0
    for t in range(5):
        obs, r, term, trunc, _ = env.step(2)
        total += r
        assert term == (t == 4)
    assert total == 1.0 and obs.argmax() == 5


def test_corridor_time_limit():
    env = Corridor(length=6)
    env.reset(seed=0)
    for _ in range(env.max_steps - 1):
        assert not env.step(0)[3]
    obs, r, term, trunc, _ = env.step(0)
    assert trunc and not term and r == 0.0
    assert env.max_steps == 24


def test_keydoor_needs_key_first():
    env = KeyDoor(length=6, key=0, start=2)
    obs, info = env.reset(seed=0)
    assert info["phase"] == "key" and obs[-1] == 0
    # Straight to the door without the key: no reward, no termination.
    for _ in range(3):
        obs, r, term, _, info = env.step(1)
    assert obs[5] == 1 and r == 0 and not term and info["phase"] == "key"
    for _ in range(5):
        obs, r, term, _, info = env.step(0)
    assert obs[-1] == 1 and info["phase"] == "door"
    rewards = [env.step(1)[1] for _ in range(5)]
    assert rewards == [0, 0, 0, 0, 1.0]


def test_keydoor_with_the_key_beyond_the_door():
    env = KeyDoor(length=6, start=0, door=1, key=5)
    env.reset(seed=0)
    obs, r, term, _, info = env.step(1)  # the door cell, no key yet: an ordinary step
    assert obs[1] == 1 and r == 0 and not term and info["phase"] == "key"
    for _ in range(4):
        obs, r, term, _, info = env.step(1)
    assert obs[5] == 1 and obs[-1] == 1 and info["phase"] == "door"
    rewards = [env.step(0)[1] for _ in range(4)]
    assert rewards == [0, 0, 0, 1.0]
    with pytest.raises(ValueError, match="door=1"):
        KeyDoor(length=6, start=1, door=1, key=5)
    with pytest.raises(ValueError, match="door=6"):
        KeyDoor(length=6, door=6)


def test_toy_bad_actions():
    with pytest.raises(ValueError, match="outside Discrete"):
        Corridor().step(3)
    with pytest.raises(ValueError, match="not an integer"):
        KeyDoor().step(0.5)


@pytest.mark.parametrize(
    "layout",
    [
        {},
        {"length": 6, "start": 0, "door": 1, "key": 5},
        {"length": 9, "key": 8, "start": 4, "door": 0},
    ],
)
def test_keydoor_oracle_solves_the_layout_in_the_fewest_steps(layout):
    env = KeyDoor(**layout)
    env.reset(seed=0)
    shortest = abs(env.key - env.start) + abs(env.door - env.key)
    phases = []
    for _ in range(env.max_steps):
        _, r, term, trunc, info = env.step(env.oracle_action())
        phases.append(info["phase"])
        if term or trunc:
            break
    assert term and r == 1.0 and info["is_success"]
    assert len(phases) == shortest
    assert phases.index("door") == abs(env.key - env.start) - 1  # the pickup step


def test_corridor_oracle_reaches_the_end():
    env = Corridor(length=5)
    env.reset(seed=0)
    rewards = [env.step(env.oracle_action())[1] for _ in range(4)]
    assert rewards == [0.0, 0.0, 0.0, 1.0]


def test_keydoor_hide_key_blanks_the_flag_only():
    layout = {"length": 6, "start": 0, "door": 1, "key": 5}
    shown, hidden = KeyDoor(**layout), KeyDoor(**layout, hide_key=True)
    shown.reset(seed=0)
    obs, info = hidden.reset(seed=0)
    phases = [info["phase"]]
    for _ in range(12):
        a = hidden.oracle_action()
        assert a == shown.oracle_action()
        o_shown, r_shown, *_ = shown.step(a)
        obs, r, term, _, info = hidden.step(a)
        assert obs[-1] == 0.0 and r == r_shown
        np.testing.assert_array_equal(obs[:-1], o_shown[:-1])
        phases.append(info["phase"])
        if term:
            break
    assert term and r == 1.0 and "door" in phases and phases[0] == "key"
