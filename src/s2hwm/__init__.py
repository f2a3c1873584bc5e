"""S2-HWM: sparse event-structured hierarchical world model.

Public API (imported lazily, so `import s2hwm` stays cheap):
`make_env`, `make_agent`, `make_config`, `train(config, run_dir)`, `evaluate(run_dir, ...)`.
"""

from __future__ import annotations

import importlib
from typing import Any

_API = {
    "make_env": ("s2hwm.envs", "make_env"),
    "make_agent": ("s2hwm.agents", "make_agent"),
    "make_config": ("s2hwm.config", "make_config"),
    "train": ("s2hwm.training.loop", "train"),
    "evaluate": ("s2hwm.training.eval_run", "evaluate"),
}

__all__ = list(_API)


def __getattr__(name: str) -> Any:
    if name in _API:
        module, attr = _API[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 's2hwm' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
