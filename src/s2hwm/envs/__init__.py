"""Environments: PegTransfer (three settings), the scripted oracle, and two toy tasks.

Importing this package registers the Gymnasium ids `s2hwm/PegTransfer-v0`,
`s2hwm/PegTransferRepeat-v0`, `s2hwm/PegTransferPerturb-v0`, `s2hwm/Corridor-v0` and
`s2hwm/KeyDoor-v0`.
"""

from __future__ import annotations

from s2hwm.envs.registration import ENV_IDS, make_env, register_envs

register_envs()

__all__ = ["ENV_IDS", "make_env", "register_envs"]
