"""Metrics of a run: `metrics.jsonl` (one JSON object per line, always with `step`) and
TensorBoard under `tb/`.

Resume policy: the stream is cut back to the checkpoint. `truncate(step)` rewrites
metrics.jsonl atomically without the lines whose `step` is beyond the checkpoint (and
without a half-written last line from a SIGKILL), and TensorBoard is opened with
`purge_step=step + 1` so it hides the dropped events too. Steps in the stream therefore stay
non-decreasing and nothing is recorded twice.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else (1e308 if value > 0 else -1e308)
    return value


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """All complete lines of a metrics.jsonl (a torn last line is skipped)."""
    out = []
    path = Path(path)
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            item = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(item, dict) and "step" in item:
            out.append(item)
    return out


class MetricsLogger:
    """Writes metrics lines and TensorBoard scalars for one run directory."""

    def __init__(self, run_dir: str | Path, resume_step: int | None = None, tensorboard=True):
        self.path = Path(run_dir) / "metrics.jsonl"
        if resume_step is not None:
            self.truncate(resume_step)
        elif self.path.exists():
            self.path.unlink()
        self._file = open(self.path, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # A fresh start hides the events of an earlier start that died before its first
            # checkpoint (purge 0); a resume hides those beyond the checkpoint.
            purge = 0 if resume_step is None else resume_step + 1
            self._tb = SummaryWriter(str(Path(run_dir) / "tb"), purge_step=purge)

    def truncate(self, step: int) -> None:
        keep = [item for item in read_metrics(self.path) if item["step"] <= step]
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w") as f:
            for item in keep:
                f.write(json.dumps(item) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def write(self, step: int, metrics: dict[str, Any]) -> None:
        item = {"step": int(step)}
        item.update({k: _jsonable(v) for k, v in metrics.items()})
        self._file.write(json.dumps(item) + "\n")
        if self._tb is not None:
            for key, value in metrics.items():
                if isinstance(value, int | float | np.number) and not isinstance(value, bool):
                    self._tb.add_scalar(key, float(value), int(step))

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self.flush()
        self._file.close()
        if self._tb is not None:
            self._tb.close()


class Mean:
    """Running means of named scalars between two log points."""

    def __init__(self):
        self._sum: dict[str, float] = {}
        self._n: dict[str, int] = {}

    def add(self, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            self._sum[k] = self._sum.get(k, 0.0) + float(v)
            self._n[k] = self._n.get(k, 0) + 1

    def result(self) -> dict[str, float]:
        out = {k: self._sum[k] / self._n[k] for k in self._sum}
        self._sum.clear()
        self._n.clear()
        return out
