"""Environment throughput measurement (used by `s2hwm bench env` and bench/env_throughput.py)."""

from __future__ import annotations

import os
import time

import numpy as np


def measure_env(
    obs: str = "dsa4", steps: int = 2000, setting: str = "single", resets: int = 20, seed: int = 0
) -> dict:
    """Random discrete actions in one process; returns steps_per_s (wall clock),
    steps_per_cpu_s, reset_s and the 1-minute load average."""
    from s2hwm.envs import make_env

    if steps < 1 or resets < 1:
        raise ValueError(f"--steps {steps} and --resets {resets} must be >= 1")
    env = make_env(setting=setting, obs=obs, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n_actions = env.action_space.n
    t0, c0 = time.perf_counter(), time.process_time()
    episodes = 0
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(n_actions)))
        if terminated or truncated:
            env.reset()
            episodes += 1
    step_time = time.perf_counter() - t0
    cpu_time = time.process_time() - c0
    t0 = time.perf_counter()
    for i in range(resets):
        env.reset(seed=seed + 1 + i)
    reset_time = (time.perf_counter() - t0) / resets
    env.close()
    return {
        "obs": obs,
        "setting": setting,
        "steps": steps,
        "steps_per_s": round(steps / step_time, 1),
        # CPU seconds of this process: less sensitive than wall time to other jobs on a
        # shared machine (but not immune: they still share caches and cores).
        "steps_per_cpu_s": round(steps / cpu_time, 1),
        "reset_s": round(reset_time, 5),
        "episodes_in_steps": episodes,
        "load_1min": round(os.getloadavg()[0], 2),
    }
