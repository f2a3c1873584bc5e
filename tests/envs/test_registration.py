"""Gymnasium ids, the make_env factory and user envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import s2hwm.envs
from s2hwm.envs import ENV_IDS, make_env
from s2hwm.envs.toy import Corridor


def test_ids_registered_on_import():
    for env_id in ENV_IDS:
        assert env_id in gym.registry
    assert s2hwm.envs.make_env is make_env


@pytest.mark.parametrize(
    ("env_id", "setting"),
    [
        ("s2hwm/PegTransfer-v0", "single"),
        ("s2hwm/PegTransferRepeat-v0", "repeat"),
        ("s2hwm/PegTransferPerturb-v0", "perturb"),
    ],
)
def test_gym_make_peg_transfer(env_id, setting):
    env = gym.make(env_id, obs="state")
    obs, info = env.reset(seed=0)
    assert env.unwrapped.setting_name == setting
    assert env.observation_space.contains(obs)
    assert env.action_space == gym.spaces.Discrete(9)
    assert set(info) >= {"is_success", "transfers_done", "phase"}
    env.close()


def test_make_env_defaults():
    env = make_env(seed=3)
    assert env.observation_space.shape == (4, 64, 64)
    assert env.observation_space.dtype == np.uint8
    assert env.action_space.n == 9
    obs, _ = env.reset()  # the constructor seed applies to the first reset
    obs2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)
    env.close()


def test_make_env_obs_and_action_modes():
    env = make_env(obs="rgb", action_mode="continuous")
    assert env.observation_space.shape == (3, 64, 64)
    assert env.action_space.shape == (5,)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.uint8 and obs.shape == (3, 64, 64)
    env.close()


def test_make_env_user_envs():
    env = make_env("s2hwm.envs.toy:Corridor", seed=1, length=5)
    assert isinstance(env.unwrapped, Corridor) and env.unwrapped.length == 5
    env.reset()
    env = make_env("s2hwm/KeyDoor-v0", seed=2)
    obs, info = env.reset()
    assert info["phase"] in ("key", "door")
    env = make_env("gymnasium:CartPole-v1", seed=0)
    assert env.reset()[0].shape == (4,)
    env = make_env("corridor")
    assert env.reset(seed=0)[0].shape == (7,)


@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("no_such_env", "unknown env name 'no_such_env'"),
        ("no_such_module_xyz:Env", "cannot import module"),
        ("s2hwm.envs.toy:Nope", "has no attribute 'Nope'"),
    ],
)
def test_make_env_bad_names(name, match):
    with pytest.raises(ValueError, match=match):
        make_env(name)


def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    from s2hwm.envs.peg_transfer import PegTransferEnv
    from s2hwm.envs.toy import KeyDoor

    for env in (PegTransferEnv(obs="dsa4", action_mode="continuous"), Corridor(), KeyDoor()):
        check_env(env, skip_render_check=True)
        env.close()
