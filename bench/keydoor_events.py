"""Where S²-HWM's event boundaries land on KeyDoor, for one config and seed.

    python bench/keydoor_events.py LABEL '{"seed": 1}'          # the test's settings, seed 1
    python bench/keydoor_events.py relu '{"world_model": {"gate_grad": "relu"}}'
    python bench/keydoor_events.py default_layout '{"env": {"kwargs": {"length": 6, "start": 2,
        "door": 5, "key": 0}}, "train": {"steps": 1500}, "flash": false}'

Trains `s2hwm` (debug preset) with the learning test's settings (tests/learning/
test_keydoor.py: OVERRIDES, hidden key flag) plus the JSON overrides given, then prints one
`RESULT` JSON line: deterministic success over 16 episodes; over 48 stochastic rollouts the
manager and ETM boundary hit rates within +/-2 (and +/-1) steps of the key pickup next to
chance (the test's measure), the gate open fraction, per-rollout offsets of gate openings
(steps >= 1) from the pickup; and a `CURVE` line of (env step, logged gate open fraction,
coarse reward loss). `"flash": true` uses a KeyDoor whose key flag shows on the pickup step
only (a transient cue). One run takes 4-9 minutes on one thread; the runs behind
docs/paper_to_code.md ("Learning test settings") were made with this script.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "learning"))
import test_keydoor as tk  # noqa: E402  (the test's settings, rollouts and measure)

from s2hwm.analysis.alignment import boundary_alignment, phase_changes  # noqa: E402
from s2hwm.config import make_config, merge_overrides  # noqa: E402
from s2hwm.training.loop import Trainer  # noqa: E402

FLASH_ID = "s2hwm-bench/FlashKeyDoor-v0"


class FlashKeyDoor(gym.Wrapper):
    """KeyDoor whose key flag is 1 on the step the key is picked up only, else 0."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.had = self.env.unwrapped.has_key
        obs = np.array(obs, copy=True)
        obs[-1] = 0.0
        return obs, info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        has = self.env.unwrapped.has_key
        obs = np.array(obs, copy=True)
        obs[-1] = float(has and not self.had)
        self.had = has
        return obs, reward, term, trunc, info


def _make_flash(**kwargs):
    from s2hwm.envs.toy import KeyDoor

    return FlashKeyDoor(KeyDoor(**kwargs))


if FLASH_ID not in gym.registry:
    gym.register(FLASH_ID, entry_point=_make_flash)


def main() -> None:
    label, extra = sys.argv[1], json.loads(sys.argv[2] if len(sys.argv) > 2 else "{}")
    flash = extra.pop("flash", False)
    if flash:
        extra.setdefault("env", {})["name"] = FLASH_ID
    over = merge_overrides(tk.OVERRIDES, extra)
    torch.manual_seed(int(over.get("seed", 0)))
    cfg = make_config("s2hwm", "debug", over)
    run_dir = Path(tempfile.mkdtemp()) / "run"
    t0 = time.perf_counter()
    trainer = Trainer(cfg, run_dir, progress=False)
    trainer.run()
    train_s = time.perf_counter() - t0

    env_id = f"s2hwm-bench/KeyDoor-{label}-v0"
    entry = _make_flash if flash else tk._make_hidden
    gym.register(env_id, entry_point=entry, kwargs=dict(cfg.env.kwargs))
    agent = trainer.agent
    evals = tk._rollouts(agent, env_id, 16, 1_000_000, mode="eval")
    rolls = tk._rollouts(agent, env_id, 48, 2_000_000, mode="train")
    manager = [(p, b) for p, b, _, _ in rolls]
    etm = [(p, tk.etm_boundaries(g, cfg.events)) for p, _, _, g in rolls]
    m2, m1, e2 = (
        boundary_alignment(manager, 2),
        boundary_alignment(manager, 1),
        boundary_alignment(etm),
    )
    offsets = []
    for phases, _, _, gates in rolls:
        changes = phase_changes(phases)  # KeyDoor: the key pickup only
        if len(changes):
            k = int(changes[0])
            opened = np.flatnonzero(gates.sum(-1) > 0)
            offsets.append([int(t - k) for t in opened if t >= 1][:4])
    curve = []
    for line in open(run_dir / "metrics.jsonl"):
        rec = json.loads(line)
        if "train/wm/gate_open" in rec:
            loss = rec.get("train/wm/coarse_reward_loss", float("nan"))
            curve.append((rec["step"], round(rec["train/wm/gate_open"], 4), round(loss, 4)))
    print("CURVE", json.dumps(curve))
    result = {
        "label": label,
        "seed": cfg.seed,
        "train_s": round(train_s),
        "success": float(np.mean([s for _, _, s, _ in evals])),
        "hit": round(m2.hit, 2),
        "chance": round(m2.chance, 2),
        "n": m2.changes,
        "hit1": round(m1.hit, 2),
        "chance1": round(m1.chance, 2),
        "etm_hit": round(e2.hit, 2),
        "etm_chance": round(e2.chance, 2),
        "gate_open": round(float(np.mean([g.mean() for *_, g in rolls])), 4),
        "gate_offsets": offsets[:8],
    }
    print("RESULT", json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
