"""Paths inside a run directory (docs/run_directory.md) and its default name."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from s2hwm.config import Config


def default_run_dir(cfg: Config) -> Path:
    env = re.sub(r"[^A-Za-z0-9_.-]+", "_", cfg.env.name).strip("_")
    return Path("runs") / f"{cfg.method}-{env}-{cfg.env.obs}-s{cfg.seed}"


@dataclass(frozen=True)
class RunPaths:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def replay(self) -> Path:
        return self.root / "replay"

    @property
    def eval(self) -> Path:
        return self.root / "eval"

    @property
    def tb(self) -> Path:
        return self.root / "tb"
