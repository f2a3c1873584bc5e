"""Gymnasium registration and the `make_env` factory."""

from __future__ import annotations

import importlib

import gymnasium as gym

ENV_IDS = {
    "s2hwm/PegTransfer-v0": ("s2hwm.envs.peg_transfer:PegTransferEnv", {"setting": "single"}),
    "s2hwm/PegTransferRepeat-v0": (
        "s2hwm.envs.peg_transfer:PegTransferEnv",
        {"setting": "repeat"},
    ),
    "s2hwm/PegTransferPerturb-v0": (
        "s2hwm.envs.peg_transfer:PegTransferEnv",
        {"setting": "perturb"},
    ),
    "s2hwm/Corridor-v0": ("s2hwm.envs.toy:Corridor", {}),
    "s2hwm/KeyDoor-v0": ("s2hwm.envs.toy:KeyDoor", {}),
}


def register_envs() -> None:
    for env_id, (entry, kwargs) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, kwargs=kwargs)


class SeedOnFirstReset(gym.Wrapper):
    """Passes `seed` to the first reset() that is not given one (for user envs)."""

    def __init__(self, env: gym.Env, seed: int | None):
        super().__init__(env)
        self._seed = seed

    def reset(self, *, seed=None, options=None):
        if seed is None:
            seed, self._seed = self._seed, None
        return self.env.reset(seed=seed, options=options)


def make_env(
    name: str = "peg_transfer",
    setting: str = "single",
    obs: str = "dsa4",
    action_mode: str = "discrete",
    seed: int | None = None,
    randomize: bool = False,
    **kwargs,
) -> gym.Env:
    """Build an environment.

    `name`: "peg_transfer" (with setting / obs / action_mode / randomize), "corridor",
    "key_door", a registered Gymnasium id (gym.make(name, **kwargs)), or "module:Name" where
    Name is an env class or callable (called with **kwargs) or a registered id. For all but
    PegTransfer, `seed` is applied by the first reset().
    """
    if name == "peg_transfer":
        from s2hwm.envs.peg_transfer import PegTransferEnv

        return PegTransferEnv(
            setting=setting,
            obs=obs,
            action_mode=action_mode,
            seed=seed,
            randomize=randomize,
            **kwargs,
        )
    if name in ("corridor", "key_door"):
        from s2hwm.envs import toy

        cls = toy.Corridor if name == "corridor" else toy.KeyDoor
        return SeedOnFirstReset(cls(**kwargs), seed)
    if name in gym.registry:
        return SeedOnFirstReset(gym.make(name, **kwargs), seed)
    if ":" in name:
        module_name, attr = name.split(":", 1)
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ValueError(f"env {name!r}: cannot import module {module_name!r} ({err})") from err
        if attr in gym.registry:
            return SeedOnFirstReset(gym.make(attr, **kwargs), seed)
        target = getattr(module, attr, None)
        if target is None:
            raise ValueError(f"env {name!r}: module {module_name!r} has no attribute {attr!r}")
        env = target(**kwargs)
        if not isinstance(env, gym.Env):
            raise ValueError(f"env {name!r}: {attr} did not return a gymnasium.Env")
        return SeedOnFirstReset(env, seed)
    raise ValueError(
        f"unknown env name {name!r}; allowed: 'peg_transfer', 'corridor', 'key_door', a "
        "registered Gymnasium id, or 'module:ClassOrId'"
    )
