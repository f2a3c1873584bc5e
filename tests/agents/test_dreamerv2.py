"""DreamerV2 baseline (a config of our world model) trains end to end for a few thousand steps."""

from __future__ import annotations

from s2hwm.config import load_yaml, make_config, parse_set
from s2hwm.training.logging import read_metrics
from s2hwm.training.loop import train

STEPS = 2000


def test_dreamerv2_trains_for_a_few_thousand_steps(tmp_path):
    cfg = make_config(
        "dreamerv2",
        "debug",
        parse_set(
            [
                "env.name=s2hwm/Corridor-v0",
                f"train.steps={STEPS}",
                "train.train_ratio=16",  # 1 update per 8 env steps: a few hundred updates
                "train.eval_every=1000",
                "train.eval_episodes=3",
            ]
        ),
    )
    out = train(cfg, tmp_path, progress=False)
    assert out["env_steps"] == STEPS and out["updates"] > 100
    stored = load_yaml(tmp_path / "config.yaml").world_model
    assert (stored.kl_balance, stored.twohot, stored.symlog_inputs, stored.act) == (
        0.8,
        False,
        False,
        "elu",
    )
    rows = read_metrics(tmp_path / "metrics.jsonl")
    train_rows = [r for r in rows if "train/wm/loss" in r]
    assert train_rows and all(abs(r["train/wm/loss"]) < 1e6 for r in train_rows)
    assert any("train/actor/entropy" in r for r in rows)
    assert [r["step"] for r in rows if "eval/success_rate" in r] == [1000, 2000]
