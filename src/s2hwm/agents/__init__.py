"""Agents: lambda-returns and normalisers (returns.py), flat DreamerV3 actor-critic (flat.py),
and `make_agent` (agent.py), which dispatches on the config."""

from s2hwm.agents.agent import DreamerAgent, make_agent

__all__ = ["DreamerAgent", "make_agent"]
