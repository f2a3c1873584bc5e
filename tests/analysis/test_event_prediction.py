"""Multi-event prediction errors from a (small, untrained) S2-HWM agent on the toy Corridor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from s2hwm.agents.agent import make_agent
from s2hwm.analysis.event_prediction import NotAvailable, errors_from_agent, normalise
from s2hwm.config import make_config, parse_set, to_dict
from s2hwm.training.envs import make_env


def _setup(method: str):
    sets = [
        "env.name=s2hwm/Corridor-v0",
        "env.obs=state",
        "env.kwargs={length: 4}",
        "events.etm_max_len=3",
    ]
    cfg = make_config(method, "debug", parse_set(sets))
    env_cfg = to_dict(cfg)["env"]

    def make(i: int):
        return make_env(env_cfg, 100 + i, randomize=False)

    probe = make(0)
    torch.manual_seed(0)
    agent = make_agent(cfg, probe.observation_space, probe.action_space)
    probe.close()
    return cfg, agent, make


def test_errors_from_agent_rows_per_boundary():
    cfg, agent, make = _setup("s2hwm")
    etm, rssm = errors_from_agent(agent, make, 1, 100, cfg.events, max_events=3)
    assert etm.shape == rssm.shape and etm.shape[1] == 3 and etm.shape[0] >= 2
    assert np.isfinite(etm[:, 0]).all() and np.isfinite(rssm[:, 0]).all()
    # Errors of one-hot states lie in [0, 2 / classes]; the last rows have fewer events ahead.
    assert np.nanmax(etm) <= 2 / cfg.world_model.classes + 1e-6
    assert np.isnan(etm[-1, 1:]).all()
    assert np.nanmean(normalise(rssm)[:, 0]) == pytest.approx(1.0)


def test_flat_agent_has_no_event_prediction():
    cfg, agent, make = _setup("gas_dreamerv3")
    with pytest.raises(NotAvailable, match="no ETM"):
        errors_from_agent(agent, make, 1, 100, cfg.events)
