"""DreamerV3 world model with optional sparse context: RSSM, heads, losses, WorldModel."""

from s2hwm.world_model.world_model import WorldModel

__all__ = ["WorldModel"]
