"""Atomic checkpoints in `RUN_DIR/checkpoints/`: `ckpt_<step>.pt` plus a `latest` pointer.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts, so it loads with
`torch.load(path, weights_only=True)`. Writes go to a temp file that is fsynced and renamed
(`os.replace`), so a SIGKILL at any moment leaves either the old or the new file, never half.
"""

from __future__ import annotations

import os
import random
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

_CKPT_RE = re.compile(r"^ckpt_(\d+)\.pt$")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read; the message names the file."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} is unreadable or corrupt: {err}") from err
    if not isinstance(data, dict) or "counters" not in data:
        raise CheckpointError(f"checkpoint {path} is not an s2hwm training checkpoint")
    return data


def python_rng_state() -> list:
    version, internal, gauss = random.getstate()
    return [int(version), list(internal), gauss]


def set_python_rng_state(state: list) -> None:
    version, internal, gauss = state
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))


def global_rng_states() -> dict[str, Any]:
    """torch (CPU and CUDA), legacy numpy and python `random` states, weights_only-safe."""
    # Legacy global state too: third-party code (gymnasium spaces, sb3) may still draw from it.
    legacy = np.random.get_state()  # noqa: NPY002
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_legacy": [
            str(legacy[0]),
            torch.from_numpy(legacy[1].astype(np.int64)),
            int(legacy[2]),
            int(legacy[3]),
            float(legacy[4]),
        ],
        "python": python_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_global_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    name, keys, pos, has_gauss, cached = states["numpy_legacy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    set_python_rng_state(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


class Checkpoints:
    """The checkpoint folder of one run: save, find the newest readable one, prune."""

    def __init__(self, directory: str | Path, keep: int = 3):
        self.dir = Path(directory)
        self.keep = max(1, keep)

    def path(self, step: int) -> Path:
        return self.dir / f"ckpt_{step:010d}.pt"

    def steps(self) -> list[int]:
        """Steps of the checkpoint files present, ascending."""
        if not self.dir.exists():
            return []
        out = []
        for p in self.dir.iterdir():
            m = _CKPT_RE.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def save(self, data: dict[str, Any], step: int, protect: set[int] | None = None) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.path(step)
        atomic_torch_save(data, path)
        atomic_write_bytes(self.dir / "latest", f"{path.name}\n".encode())
        self.prune(protect or set())
        return path

    def prune(self, protect: set[int]) -> None:
        steps = self.steps()
        for step in steps[: -self.keep]:
            if step not in protect:
                self.path(step).unlink(missing_ok=True)

    def latest_path(self) -> Path | None:
        pointer = self.dir / "latest"
        if pointer.is_file():
            name = pointer.read_bytes().decode("utf-8", errors="replace").strip()
            if _CKPT_RE.match(name) and (self.dir / name).is_file():
                return self.dir / name
        steps = self.steps()
        return self.path(steps[-1]) if steps else None

    def load_latest(self) -> tuple[dict[str, Any], Path] | None:
        """Newest readable checkpoint; an unreadable one is reported and the previous tried."""
        first = self.latest_path()
        if first is None:
            return None
        candidates = [first] + [
            self.path(s) for s in reversed(self.steps()) if self.path(s) != first
        ]
        errors = []
        for path in candidates:
            try:
                return load_checkpoint(path), path
            except CheckpointError as err:
                errors.append(str(err))
                warnings.warn(f"{err}; trying the previous checkpoint", stacklevel=2)
        raise CheckpointError(
            "no readable checkpoint in " + str(self.dir) + ": " + "; ".join(errors)
        )
