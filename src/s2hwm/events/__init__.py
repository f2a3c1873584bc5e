"""Event evidence: acceptance rules, ETM segments and the Event Transition Model."""

from s2hwm.events.acceptance import (
    ManagerSchedule,
    accept_etm,
    accept_manager,
    etm_step,
    event_evidence,
    manager_step,
)
from s2hwm.events.segments import boundary_targets, etm_segments, gather_time, next_boundary_index

__all__ = [
    "ManagerSchedule",
    "accept_etm",
    "accept_manager",
    "boundary_targets",
    "etm_segments",
    "etm_step",
    "event_evidence",
    "gather_time",
    "manager_step",
    "next_boundary_index",
]
