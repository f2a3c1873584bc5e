"""Sequence replay: per-environment ring buffers, uniform [B, T] windows, chunks on disk.

Every training environment owns one stream; all streams advance together (one vector step
writes one row into each), so the storage of key `k` is a single array `[E, C, ...]` and the
row of global vector step `i` lives at column `i % C`. Windows are sampled uniformly over
(stream, start) and may span episode boundaries (`is_first` marks resets, as DreamerV3).

Persistence: each time `chunk` vector steps have been added, that block is written to
`<dir>/chunk_<start>_<end>.npz` (atomic: tmp, fsync, os.replace). At checkpoint time the
rows since the last full chunk go to `partial_<start>_<end>.npz`. All files agree on every
row they share (files from beyond a resume point are deleted on resume), so reloading just
copies each file's overlap with the wanted range `[count - size, count)`.
"""

from __future__ import annotations

import mmap
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

KEYS_FLAGS = ("is_first", "is_terminal", "is_last")
_FILE_RE = re.compile(r"^(chunk|partial)_(\d+)_(\d+)\.npz$")


class ReplayError(RuntimeError):
    """Replay files missing or inconsistent with the checkpoint."""


def lazy_zeros(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A zero array in its own anonymous memory map: the kernel commits its pages only when
    they are written, and returns them when the array is freed, so a 500k-step replay of
    4 x 64 x 64 observations costs memory only as it fills."""
    count = int(np.prod(shape, dtype=np.int64))
    dtype = np.dtype(dtype)
    buf = mmap.mmap(-1, max(1, count * dtype.itemsize))
    return np.frombuffer(buf, dtype=dtype, count=count).reshape(shape)


def atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Compressed .npz written to a temp file, fsynced, then renamed over `path`."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Replay:
    """FIFO sequence replay of `capacity` rows in total, split over `num_streams` streams.

    spec: {key: (shape, dtype)} of one row, e.g. {"obs": ((4, 64, 64), uint8), ...}.
    """

    def __init__(
        self,
        spec: dict[str, tuple[tuple[int, ...], Any]],
        num_streams: int,
        capacity: int,
        seed: int,
        directory: str | Path | None = None,
        chunk: int = 1024,
    ):
        self.num_streams = num_streams
        self.capacity = max(1, capacity // num_streams)  # C: rows per stream
        # Chunks count vector steps; `chunk` counts rows (env steps) over all streams.
        self.chunk = max(1, min(chunk // num_streams, self.capacity))
        self.spec = {k: (tuple(shape), np.dtype(dtype)) for k, (shape, dtype) in spec.items()}
        self.data = {
            k: lazy_zeros((num_streams, self.capacity, *shape), dtype)
            for k, (shape, dtype) in self.spec.items()
        }
        self.count = 0  # vector steps added since the start of the run
        self.rng = np.random.default_rng(seed)
        self.dir = Path(directory) if directory is not None else None
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)

    # ---- size -----------------------------------------------------------------------------
    @property
    def steps_per_stream(self) -> int:
        return min(self.count, self.capacity)

    def __len__(self) -> int:
        """Rows held over all streams (env steps)."""
        return self.steps_per_stream * self.num_streams

    # ---- writing --------------------------------------------------------------------------
    def add(self, row: dict[str, np.ndarray]) -> None:
        """Append one vector step: every key `[E, ...]`."""
        col = self.count % self.capacity
        for k, arr in self.data.items():
            arr[:, col] = row[k]
        self.count += 1
        if self.dir is not None and self.count % self.chunk == 0:
            start = self.count - self.chunk
            self._write("chunk", start, self.count)
            # Partials inside this chunk are now redundant.
            for kind, s, e, path in self._files():
                if kind == "partial" and s >= start and e <= self.count:
                    path.unlink(missing_ok=True)

    def _rows(self, start: int, end: int) -> dict[str, np.ndarray]:
        cols = np.arange(start, end) % self.capacity
        return {k: arr[:, cols] for k, arr in self.data.items()}

    def _write(self, kind: str, start: int, end: int) -> None:
        assert self.dir is not None
        atomic_savez(self.dir / f"{kind}_{start:012d}_{end:012d}.npz", self._rows(start, end))

    def _files(self) -> list[tuple[str, int, int, Path]]:
        if self.dir is None or not self.dir.exists():
            return []
        out = []
        for path in self.dir.iterdir():
            m = _FILE_RE.match(path.name)
            if m:
                out.append((m.group(1), int(m.group(2)), int(m.group(3)), path))
        return sorted(out, key=lambda f: (f[1], f[2]))

    # ---- sampling -------------------------------------------------------------------------
    def _starts(self, length: int, within: tuple[int, int] | None) -> tuple[int, int]:
        """[lo, hi): the vector steps a held `length`-step window (inside `within`) may start."""
        lo, hi = self.count - self.steps_per_stream, self.count - length + 1
        if within is not None:
            lo, hi = max(lo, within[0]), min(hi, within[1] - length + 1)
        return lo, hi

    def holds(self, length: int, within: tuple[int, int] | None = None) -> bool:
        """Whether `sample(..., length, within)` has a window to draw."""
        lo, hi = self._starts(length, within)
        return hi > lo

    def sample(
        self,
        batch: int,
        length: int,
        within: tuple[int, int] | None = None,
        steps: bool = False,
    ) -> dict[str, np.ndarray]:
        """Uniform windows `[batch, length, ...]` from the stored rows; with `within=(lo, hi)`,
        only windows that lie inside vector steps [lo, hi) of the run (e.g. its oracle prefill);
        with `steps`, also key "step": the run's vector step of every row [batch, length].
        """
        held = self.steps_per_stream
        if held < length:
            raise ReplayError(f"replay holds {held} steps per stream, need {length} to sample")
        lo, hi = self._starts(length, within)
        if hi <= lo:
            raise ReplayError(
                f"replay holds no {length}-step window inside steps {within[0]}..{within[1]}"
            )
        stream = self.rng.integers(0, self.num_streams, size=batch)
        start = self.rng.integers(lo, hi, size=batch)
        step = start[:, None] + np.arange(length)[None, :]  # vector step of every row
        rows, cols = stream[:, None], step % self.capacity
        out = {k: arr[rows, cols] for k, arr in self.data.items()}
        if steps:
            out["step"] = step
        return out

    # ---- checkpointing --------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        """Persist the tail since the last full chunk; return bookkeeping for the checkpoint."""
        last_full = self.count - self.count % self.chunk
        if self.dir is not None and self.count > last_full:
            self._write("partial", last_full, self.count)
            for kind, s, e, path in self._files():
                if kind == "partial" and s == last_full and e < self.count:
                    path.unlink(missing_ok=True)
        return {
            "count": self.count,
            "num_streams": self.num_streams,
            "capacity": self.capacity,
            "chunk": self.chunk,
            "rng": rng_state(self.rng),
        }

    def load(self, state: dict[str, Any]) -> None:
        """Rebuild the exact contents at checkpoint time from the chunk files."""
        for key in ("num_streams", "capacity", "chunk"):
            if int(state[key]) != getattr(self, key):
                raise ReplayError(
                    f"replay {key} in checkpoint ({state[key]}) differs from config "
                    f"({getattr(self, key)})"
                )
        count = int(state["count"])
        lo = count - min(count, self.capacity)
        covered = np.zeros(count - lo, dtype=bool)
        for _kind, s, e, path in self._files():
            a, b = max(s, lo), min(e, count)
            if a >= b:
                continue
            try:
                with np.load(path) as f:
                    cols = np.arange(a, b) % self.capacity
                    for k, arr in self.data.items():
                        arr[:, cols] = f[k][:, a - s : b - s]
            except Exception as err:
                raise ReplayError(f"unreadable replay file {path}: {err}") from err
            covered[a - lo : b - lo] = True
        if not covered.all():
            missing = np.flatnonzero(~covered) + lo
            raise ReplayError(
                f"replay files in {self.dir} miss vector steps {missing[0]}..{missing[-1]} "
                f"needed to resume at replay step {count}"
            )
        self.count = count
        set_rng_state(self.rng, state["rng"])
        self.drop_after(count)

    def drop_after(self, count: int) -> None:
        """Files reaching beyond `count` hold rows of a run that is being replaced."""
        stale = [f for f in self._files() if f[2] > count]
        if stale and self.count % self.chunk:
            self.save()  # keep the rows we just loaded on disk before deleting their source
        for _kind, _s, e, path in stale:
            if e > count:
                path.unlink(missing_ok=True)

    def prune(self, keep_from: int) -> None:
        """Delete files whose rows all lie before vector step `keep_from - capacity`."""
        limit = keep_from - self.capacity
        for _kind, _s, e, path in self._files():
            if e <= limit:
                path.unlink(missing_ok=True)


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """A weights_only-loadable form of a Generator's state (big ints as decimal strings)."""
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def set_rng_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = {
        "bit_generator": state["bit_generator"],
        "state": {"state": int(state["state"]), "inc": int(state["inc"])},
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }
