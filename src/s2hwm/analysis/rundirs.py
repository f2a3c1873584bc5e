"""Reading saved run directories: config, metrics, checkpoints, eval results, episode records.

A run directory (docs/run_directory.md) holds `config.yaml`, `metrics.jsonl`,
`checkpoints/ckpt_<step>.pt` (`.zip` for the sb3 PPO baseline), `eval/<setting>_<step>.json`
and `eval/*episodes*<step>*.npz`. Everything here only reads files, so the report and the sweep
runner can inspect runs of any method without building a model.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

SETTINGS = ("single", "repeat", "perturb")
_CKPT = re.compile(r"^ckpt_(\d+)\.(pt|zip)$")
_EVAL = re.compile(r"^(single|repeat|perturb)_(\d+)\.json$")  # from `s2hwm eval`
_TRAIN_EVAL = re.compile(r"^step_(\d+)\.json$")  # periodic eval in training, on env.setting


@dataclass
class Run:
    """One training run directory, described by its resolved config."""

    path: Path
    method: str
    seed: int
    config: dict[str, Any]

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def steps(self) -> int:
        return int(self.config.get("train", {}).get("steps", 0))

    @property
    def prefill(self) -> int:
        train = self.config.get("train", {})
        if self.method == "ppo":
            return 0  # on-policy from the first step: no replay to prefill
        return int(train.get("prefill_random", 0)) + int(train.get("prefill_oracle", 0))


def load_run(path: str | Path) -> Run:
    path = Path(path)
    config = yaml.safe_load((path / "config.yaml").read_text()) or {}
    return Run(path, str(config.get("method", "?")), int(config.get("seed", 0)), config)


def find_runs(roots: list[str | Path] | str | Path) -> list[Run]:
    """Run directories (those with a config.yaml) at or one level below each root."""
    if isinstance(roots, str | Path):
        roots = [roots]
    found: dict[Path, Run] = {}
    for root in map(Path, roots):
        if not root.exists():
            raise FileNotFoundError(f"no such run directory: {root}")
        candidates = [root] if (root / "config.yaml").exists() else sorted(root.iterdir())
        for cand in candidates:
            if (cand / "config.yaml").is_file():
                found[cand.resolve()] = load_run(cand)
    return sorted(found.values(), key=lambda r: (r.method, r.seed, r.name))


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """All rows of RUN_DIR/metrics.jsonl; a torn last line (a run killed mid-write) is skipped."""
    from s2hwm.training.logging import read_metrics as read_jsonl

    return read_jsonl(Path(run_dir) / "metrics.jsonl")


def metric_series(rows: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps [N], values [N]) of one metric key, in file order."""
    pairs = [(r["step"], r[key]) for r in rows if key in r and r[key] is not None]
    if not pairs:
        return np.zeros(0), np.zeros(0)
    steps, values = zip(*pairs)
    return np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64)


def checkpoint_steps(run_dir: str | Path) -> list[int]:
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    steps = [int(m.group(1)) for p in folder.iterdir() if (m := _CKPT.match(p.name))]
    return sorted(set(steps))


def checkpoint_path(run_dir: str | Path, step: int) -> Path | None:
    """The checkpoint file of `step` (names may be zero-padded: ckpt_0000003000.pt)."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return None
    for p in sorted(folder.iterdir()):
        if (m := _CKPT.match(p.name)) and int(m.group(1)) == step:
            return p
    return None


def _train_eval_setting(path: Path) -> str:
    try:
        return str(json.loads(path.read_text()).get("setting", "single"))
    except (OSError, json.JSONDecodeError):
        return ""


def eval_files(run_dir: str | Path) -> dict[tuple[str, int], Path]:
    """{(setting, step): eval JSON}. `<setting>_<step>.json` (written by `s2hwm eval`) wins
    over the training loop's periodic `step_<step>.json` for the same setting and step."""
    folder = Path(run_dir) / "eval"
    out: dict[tuple[str, int], Path] = {}
    if not folder.is_dir():
        return out
    paths = sorted(folder.iterdir())
    for p in paths:
        if m := _TRAIN_EVAL.match(p.name):
            out[(_train_eval_setting(p), int(m.group(1)))] = p
    for p in paths:
        if m := _EVAL.match(p.name):
            out[(m.group(1), int(m.group(2)))] = p
    return out


def eval_steps(run_dir: str | Path) -> dict[str, list[int]]:
    """{setting: sorted steps with an eval JSON}."""
    out: dict[str, list[int]] = {s: [] for s in SETTINGS}
    for setting, step in eval_files(run_dir):
        out.setdefault(setting, []).append(step)
    return {k: sorted(v) for k, v in out.items()}


def eval_path(run_dir: str | Path, setting: str, step: int) -> Path:
    """Where `s2hwm eval` writes (and the report looks first for) one eval result."""
    return Path(run_dir) / "eval" / f"{setting}_{step}.json"


def read_eval(run_dir: str | Path, setting: str, step: int) -> dict[str, Any] | None:
    path = eval_files(run_dir).get((setting, step))
    if path is None:
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def eval_success_rate(result: dict[str, Any]) -> float:
    """Fraction of successful episodes in one eval JSON, in [0, 1]."""
    if "success_rate" in result:
        return float(result["success_rate"])
    episodes = result.get("episodes") or []
    flags = [bool(e.get("success", e.get("is_success", False))) for e in episodes]
    if not flags:
        raise ValueError("eval result has neither success_rate nor episodes")
    return float(np.mean(flags))


def eval_episode_count(result: dict[str, Any]) -> int:
    for key in ("episodes", "returns", "lengths"):
        value = result.get(key)
        if isinstance(value, list):
            return len(value)
        if isinstance(value, int):
            return value
    return int(result.get("num_episodes", 0))


def episode_files(run_dir: str | Path, step: int | None = None) -> list[Path]:
    """Episode-record archives in RUN_DIR/eval, optionally those of one checkpoint step."""
    folder = Path(run_dir) / "eval"
    if not folder.is_dir():
        return []
    files = sorted(folder.glob("*episodes*.npz"))
    if step is None:
        return files
    return [p for p in files if int(step) in map(int, re.findall(r"\d+", p.stem))]


def episode_setting(path: Path, default: str = "single") -> str:
    """The eval setting an archive belongs to, from its name (training's periodic eval archives
    `episodes_step_<N>.npz` hold the run's own env.setting: pass it as `default`)."""
    for setting in SETTINGS:
        if setting in path.stem:
            return setting
    return default


def load_episodes(path: str | Path) -> list[dict[str, np.ndarray]]:
    """Split an episode archive into one dict of per-step arrays per episode.

    Accepted layouts: keys `<i>/<name>` or `ep<i>/<name>` (one group per episode), or flat
    arrays concatenated over episodes with `lengths` [E] (or `episode` [sum T] ids).
    Arrays that do not have one row per step (e.g. `phase_names`) are copied to every episode.
    """
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    grouped: dict[int, dict[str, np.ndarray]] = {}
    shared: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        m = re.match(r"^(?:ep|episode_?)?(\d+)[/_](.+)$", key)
        if "/" in key and m:
            grouped.setdefault(int(m.group(1)), {})[m.group(2)] = value
        else:
            shared[key] = value
    if grouped:
        return [{**shared, **grouped[i]} for i in sorted(grouped)]
    if "lengths" in shared or "length" in shared:
        lengths = np.asarray(shared.pop("lengths", shared.pop("length", None))).astype(int)
    elif "episode" in shared:
        ids = np.asarray(shared.pop("episode")).astype(int)
        lengths = np.bincount(ids)
    else:
        return [shared]
    total = int(lengths.sum())
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    episodes = []
    for i in range(len(lengths)):
        ep = {}
        for key, value in shared.items():
            if value.ndim and value.shape[0] == total:
                ep[key] = value[bounds[i] : bounds[i + 1]]
            else:
                ep[key] = value
        episodes.append(ep)
    return episodes


def last_step(run_dir: str | Path) -> int:
    """Largest env step recorded by a checkpoint or a metrics row (0 for a fresh run)."""
    steps = checkpoint_steps(run_dir)
    rows = read_metrics(run_dir)
    return max([0, *steps, *(int(r["step"]) for r in rows)])
