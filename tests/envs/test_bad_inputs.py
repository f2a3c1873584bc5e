"""Bad input gives a clear error that names the bad value and what is allowed."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.error import ResetNeeded

from s2hwm.envs import make_env
from s2hwm.envs.peg_transfer import PegTransferEnv


@pytest.fixture(scope="module")
def discrete_env():
    env = PegTransferEnv(obs="state")
    env.reset(seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def box_env():
    env = PegTransferEnv(obs="state", action_mode="continuous")
    env.reset(seed=0)
    yield env
    env.close()


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (9, r"action 9 is outside Discrete\(9\); allowed: 0..8"),
        (-1, r"action -1 is outside Discrete\(9\)"),
        (np.int64(12), r"action 12 is outside"),
        (1.0, r"action 1.0 \(type float\) is not an integer; allowed: an int in \[0, 8\]"),
        ("x+", r"action 'x\+' \(type str\) is not an integer"),
        (True, r"is not an integer"),
        (np.array([1, 2]), r"is not an integer"),
    ],
)
def test_bad_discrete_actions(discrete_env, action, match):
    with pytest.raises(ValueError, match=match):
        discrete_env.step(action)


def test_numpy_integer_actions_are_fine(discrete_env):
    discrete_env.step(np.int64(3))
    discrete_env.step(np.array(2))


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(4), r"action shape \(4,\) is wrong; allowed: \(5,\)"),
        (np.zeros((1, 5)), r"action shape \(1, 5\) is wrong"),
        (np.array([1.5, 0, 0, 0, 0]), r"outside Box\(-1, 1, \(5,\)\); allowed: \[-1, 1\]"),
        (np.array([np.nan, 0, 0, 0, 0]), r"outside Box"),
        (np.array(["a"] * 5), r"action dtype <U1 is not numeric"),
    ],
)
def test_bad_continuous_actions(box_env, action, match):
    with pytest.raises(ValueError, match=match):
        box_env.step(action)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"setting": "double"}, r"unknown setting 'double'; allowed: single, repeat, perturb"),
        ({"obs": "depth"}, r"unknown obs 'depth'; allowed: dsa4, rgb, state"),
        ({"action_mode": "joint"}, r"unknown action_mode 'joint'; allowed: discrete, continuous"),
        ({"render_mode": "human"}, r"unknown render_mode 'human'"),
        ({"max_steps": 0}, r"max_steps 0 is not a positive integer; allowed: an int >= 1"),
        ({"max_steps": -3}, r"max_steps -3 is not a positive integer"),
        ({"max_steps": 2.5}, r"max_steps 2.5 is not a positive integer"),
        ({"image_noise": "yes"}, r"image_noise 'yes' is not a bool"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kwargs)


def test_step_after_termination_needs_reset():
    env = PegTransferEnv(obs="state", max_steps=2)
    with pytest.raises(ResetNeeded, match="never reset"):
        env.step(0)
    env.reset(seed=0)
    env.step(0)
    assert env.step(0)[3]  # truncated
    with pytest.raises(ResetNeeded, match="call reset"):
        env.step(0)
    env.reset()
    env.step(0)  # fine again
    env.close()
