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


class RunDirLocked(RuntimeError):
    """Another live process is training in this run directory."""


class RunLock:
    """An exclusive lock on RUN_DIR/.lock (fcntl.flock) held while a process trains there, so
    two processes never write one run directory. The kernel drops the lock when its holder
    dies (SIGKILL included), so a stale lock file never blocks a resume. The file holds the
    holder's PID, for the error message."""

    def __init__(self, root: Path):
        self.path = Path(root) / ".lock"
        self._file = None

    def acquire(self) -> None:
        import fcntl
        import os

        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+")  # noqa: SIM115 (held open for the lock's lifetime)
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip() or "?"
            f.close()
            raise RunDirLocked(
                f"{self.path.parent} is in use by a live process (pid {pid}); stop it "
                "(SIGTERM writes a checkpoint) before resuming, or choose another run directory"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._file = f

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the descriptor releases the flock
            self._file = None
