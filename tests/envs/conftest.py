"""Shared fixtures for the environment tests."""

from __future__ import annotations

import pytest

from s2hwm.envs.peg_transfer import PegTransferEnv


@pytest.fixture(scope="module")
def state_env():
    env = PegTransferEnv(obs="state")
    yield env
    env.close()


@pytest.fixture(scope="module")
def dsa_env():
    env = PegTransferEnv(obs="dsa4")
    yield env
    env.close()
