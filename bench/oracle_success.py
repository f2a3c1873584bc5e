"""Scripted-oracle success on PegTransfer over seeded episodes, with the failed seeds.

    PYTHONPATH=src python bench/oracle_success.py [--settings single repeat perturb]
        [--episodes 50] [--seed 0]

Episode i uses seed + i (as `s2hwm oracle` and tests/envs/test_oracle.py). Prints one JSON line
per setting: success rate, mean steps, failed seeds, successful episodes whose phase labels go
backwards (the order check of test_oracle.py), and for perturb how the dropped block landed
(upright, or on its side: the block's up axis z below 0.5 ten steps after the drop, measured
on a copy of the episode in which the tool moves straight up after the drop).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from s2hwm.envs.oracle import Oracle, run_episode
from s2hwm.envs.peg_transfer import PegTransferEnv
from s2hwm.envs.phases import PHASES


def phase_order_ok(infos) -> bool:
    done, last = 0, -1
    for info in infos:
        if info["transfers_done"] != done:
            done, last = info["transfers_done"], -1
        k = PHASES.index(info["phase"])
        if k < last and not (info["dropped"] and k <= PHASES.index("approach-grasp")):
            return False
        last = k
    return True


def drop_landing(env, oracle, seed: int) -> dict | None:
    """Replay the episode to the drop, then move the tool up for 10 steps; how it landed."""
    oracle.reset()
    env.reset(seed=seed)
    for _ in range(env.max_steps):
        _, _, term, trunc, info = env.step(oracle.act())
        if info["dropped"] or term or trunc:
            break
    if not info["dropped"] or term or trunc:
        return None
    height = float(env.block_pos[2])
    for _ in range(10):
        env.step(5)
    return {"drop_z": round(height, 4), "up_z": round(env.block_up_z(), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--settings", nargs="+", default=["single", "repeat", "perturb"])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for setting in args.settings:
        env = PegTransferEnv(setting=setting, obs="state")
        oracle = Oracle(env)
        t0 = time.perf_counter()
        ok_all, steps, failed, backwards, landings = [], [], [], [], []
        for i in range(args.episodes):
            seed = args.seed + i
            ok, n, infos = run_episode(env, oracle, seed=seed)
            ok_all.append(ok)
            steps.append(n)
            if not ok:
                failed.append(seed)
            elif not phase_order_ok(infos):
                backwards.append(seed)
            if setting == "perturb":
                landings.append(drop_landing(env, oracle, seed))
        row = {
            "setting": setting,
            "episodes": args.episodes,
            "seeds": [args.seed, args.seed + args.episodes - 1],
            "success_rate": float(np.mean(ok_all)),
            "mean_steps": float(np.mean(steps)),
            "failed_seeds": failed,
            "phase_order_backwards": backwards,
            "seconds": round(time.perf_counter() - t0, 1),
        }
        if setting == "perturb":
            drops = [d for d in landings if d is not None]
            row["drops"] = len(drops)
            row["drops_on_side"] = sum(d["up_z"] < 0.5 for d in drops)
            row["mean_drop_z"] = float(np.mean([d["drop_z"] for d in drops])) if drops else None
        print(json.dumps(row))
        env.close()


if __name__ == "__main__":
    main()
