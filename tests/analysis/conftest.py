"""Synthetic run directories with known numbers, in the layout of docs/run_directory.md."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

HIERARCHICAL = ("s2hwm", "s2hwm_fixed_k", "s2hwm_no_etm")


def make_run(
    root: Path,
    method: str,
    seed: int,
    successes: dict[str, dict[int, int]] | None = None,
    episodes: int = 50,
    ckpts: tuple[int, ...] = (),
    steps: int = 3000,
    records_step: int | None = None,
    etm_errors: bool = False,
) -> Path:
    """One run directory. successes: {setting: {step: successful episodes out of `episodes`}}
    (written as `s2hwm eval` JSONs); ckpts: checkpoint steps (empty files)."""
    run = root / f"{method}-peg_transfer-dsa4-s{seed}"
    (run / "eval").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    config = {
        "method": method,
        "seed": seed,
        "env": {"name": "peg_transfer", "setting": "single"},
        "train": {"steps": steps, "prefill_random": 500, "prefill_oracle": 0},
        "etm": {"enabled": method in ("s2hwm", "s2hwm_fixed_k")},
    }
    (run / "config.yaml").write_text(yaml.safe_dump(config))
    rng = np.random.default_rng([seed, len(method)])
    skill = {"ppo": 0.0, "gas_dreamerv3": 0.6}.get(method, 0.9)
    with open(run / "metrics.jsonl", "w") as f:
        for step in range(50, steps + 1, 50):
            p = min(1.0, step / steps) * skill * (0.9 + 0.05 * seed)
            ok = float(rng.random() < p)
            f.write(json.dumps({"step": step, "episode/return": ok, "episode/success": ok}) + "\n")
            if step % 1000 == 0:
                f.write(json.dumps({"step": step, "eval/success_rate": p, "eval/return": p}) + "\n")
    for step in ckpts:
        (run / "checkpoints" / f"ckpt_{step}.pt").write_bytes(b"")
    for setting, by_step in (successes or {}).items():
        for step, k in by_step.items():
            flags = [1.0] * k + [0.0] * (episodes - k)
            result = {
                "step": step,
                "setting": setting,
                "episodes": episodes,
                "success_rate": k / episodes,
                "successes": flags,
                "returns": flags,
                "lengths": [100] * episodes,
            }
            (run / "eval" / f"{setting}_{step}.json").write_text(json.dumps(result))
    if records_step is not None:
        write_records(run / "eval" / f"episodes_step_{records_step}.npz", method, rng, etm_errors)
    return run


def write_records(path: Path, method: str, rng, etm_errors: bool, n_eps: int = 3) -> None:
    """Flat episode records (eval's layout): per-step arrays concatenated, split by lengths."""
    phases = ("approach-source", "approach-grasp", "grasp-lift", "place-align", "release-stable")
    lengths, cols = (
        [],
        {
            "action": [],
            "reward": [],
            "phase": [],
            "extra_gate": [],
            "extra_boundary": [],
            "extra_code": [],
        },
    )
    for _ in range(n_eps):
        T = 60
        lengths.append(T)
        phase_id = np.minimum(np.arange(T) // 12, 4)
        cols["phase"] += [phases[i] for i in phase_id]
        # Action j is the favourite of phase j (x-, x+, y-, y+, z-), code 10 + phase.
        action = np.where(rng.random(T) < 0.7, phase_id, rng.integers(0, 9, T))
        cols["action"].append(action)
        reward = np.zeros(T, np.float32)
        reward[-1] = 1.0
        cols["reward"].append(reward)
        boundary = np.zeros(T, bool)
        boundary[::12] = True
        cols["extra_boundary"].append(boundary)
        cols["extra_code"].append(10 + phase_id)
        gate = (rng.random((T, 16)) < 0.05).astype(np.float32)
        gate[boundary] = 1.0
        cols["extra_gate"].append(gate)
    arrays = {"lengths": np.array(lengths), "phase": np.array(cols["phase"])}
    for key in ("action", "reward", "extra_gate", "extra_code", "extra_boundary"):
        arrays[key] = np.concatenate(cols[key])
    if method not in HIERARCHICAL:
        for key in ("extra_gate", "extra_code", "extra_boundary"):
            arrays.pop(key)
    if etm_errors:
        # [N, K] errors k events ahead: ETM grows slowly, the RSSM rollout quickly.
        k = np.arange(1, 6)
        arrays["etm_error"] = 0.2 * (1 + 0.1 * (k - 1)) * rng.uniform(0.8, 1.2, (8, 5))
        arrays["rssm_error"] = 0.1 * k**1.5 * rng.uniform(0.8, 1.2, (8, 5))
        arrays["rssm_error"][0, 3:] = np.nan
    np.savez(path, **arrays)


@pytest.fixture
def fake_run():
    return make_run
