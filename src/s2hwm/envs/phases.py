"""Post-hoc phase labels from the simulator state (evaluation and plots only; never an input
to the agent).

The five labels follow the paper's figure: approach-source (tool travelling towards the
target block), approach-grasp (tool at the block, aligning, closing and lifting by friction
until SurRoL's weld), grasp-lift (block welded to the jaws,
rising until it clears the pegs), place-align (carried block moving over, aligning with and
lowering onto the goal peg), release-stable (block released on the goal peg).
"""

from __future__ import annotations

import numpy as np

PHASES = ("approach-source", "approach-grasp", "grasp-lift", "place-align", "release-stable")
NEAR_BLOCK = 0.06  # tip within this distance of the grasp point: approach-grasp
GOAL_XY = 0.025  # SurRoL's success tolerance
CLEAR_Z = 0.14  # lift of the block above its resting height at which it clears the pegs


def phase_label(
    tip: np.ndarray,
    grasp_point: np.ndarray,
    block: np.ndarray,
    goal: np.ndarray,
    held: bool,
    lifted_clear: bool,
    reached: bool = False,
) -> str:
    """Label one step. `held`: the grasp holds the block (SurRoL's weld: until friction alone
    has lifted the block to the weld height, closing and lifting is still part of the grasp
    attempt, approach-grasp, and a slip stays in it); `lifted_clear`: since this grasp began the
    block has risen CLEAR_Z above its resting height (so lowering onto the goal stays
    place-align); `reached`: in this transfer (or since a drop) the tool has already come within
    NEAR_BLOCK of the grasp point, so backing off to realign or re-grasp stays approach-grasp."""
    at_goal = np.linalg.norm(block[:2] - goal[:2]) < GOAL_XY
    if held:
        return "place-align" if lifted_clear else "grasp-lift"
    if at_goal:
        return "release-stable"
    if reached or np.linalg.norm(tip - grasp_point) < NEAR_BLOCK:
        return "approach-grasp"
    return "approach-source"
