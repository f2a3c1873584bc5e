"""Baselines with training loops of their own; importing this package registers their runners
(`training.methods`): `ppo` (stable-baselines3 PPO on RGB)."""

from s2hwm.baselines import ppo

__all__ = ["ppo"]
