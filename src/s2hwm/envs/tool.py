"""A PSM-like instrument built from primitives: shaft through a remote centre of motion (RCM),
a wrist, and two revolute jaws.

The wrist and jaws form one multibody whose base frame is the *tool tip* (the grasp point
between the jaws). A fixed constraint drives that frame to the commanded tip pose, in place of
SurRoL's 200-iteration IK: like the dVRK PSM in SurRoL, roll and pitch stay fixed (jaws point
down) and only the yaw varies. The shaft is a visual body re-aimed each step so that it runs
from the wrist through the RCM, as on the real robot.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from s2hwm.envs.scene import SCALE, prism_visual, regular_polygon

# Jaws short and thin enough that, open (+-20 deg), the inner jaw fits between the peg and the
# block's hole wall while the outer one passes outside the wall (the tool collides with pegs).
JAW_LENGTH = 0.006 * SCALE
PIVOT_ABOVE_TIP = 0.004 * SCALE  # the tip (grasp point) lies this far below the jaw pivots
PIVOT_OFFSET = np.array([0.0, 0.0, PIVOT_ABOVE_TIP])

# SurRoL's PSM workspace (PsmEnv.workspace_limits1, world units). It bounds the jaw pivot
# (SurRoL's EEF link, the point its IK drives), not the tip between the jaws.
WORKSPACE_LOW = np.array([2.5, -0.25, 3.426])
WORKSPACE_HIGH = np.array([3.0, 0.25, 3.776])
# SurRoL's _set_action clips the commanded EEF position to the workspace widened by these
# margins ("to ensure convergence"): 0.02 in x and y on both sides, 0.08 above.
CLIP_LOW = WORKSPACE_LOW - np.array([0.02, 0.02, 0.0])
CLIP_HIGH = WORKSPACE_HIGH + np.array([0.02, 0.02, 0.08])
YAW_LIMIT = math.radians(90.0)  # jaws are symmetric under 180 deg, so +-90 covers every grasp
# SurRoL's start pose: the EEF at (x_min, y_max, z_max) of the workspace, yaw 0, jaw open.
INITIAL_PIVOT = np.array([WORKSPACE_LOW[0], WORKSPACE_HIGH[1], WORKSPACE_HIGH[2]])
INITIAL_TIP = INITIAL_PIVOT - PIVOT_OFFSET
JAW_OPEN = math.radians(20.0)
JAW_CLOSED = 0.0
JAW_HALF = (0.0012 * SCALE, 0.0003 * SCALE, JAW_LENGTH / 2)  # (along wall, thickness, length)
JAW_PIVOT_Y = JAW_HALF[1] + 0.0001 * SCALE  # closed jaws leave a 0.2 mm (unscaled) gap
WRIST_HALF = (0.0018 * SCALE, 0.0018 * SCALE, 0.003 * SCALE)
SHAFT_RADIUS = 0.0025 * SCALE
SHAFT_LENGTH = 0.25 * SCALE
RCM = np.array([2.30, 0.0, 4.35])

TOOL_FORCE = 30.0  # max force of the driving constraint
JAW_FORCE = 2.0  # jaw motor force of each jaw joint (SurRoL's Psm.move_jaw)

GREY = (0.55, 0.57, 0.60, 1.0)
DARK = (0.25, 0.25, 0.27, 1.0)


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class Tool:
    """The instrument in one PyBullet client; `command` sets the tip pose and jaw target."""

    def __init__(self, client: int):
        self.client = client
        c = client
        wrist_z = PIVOT_ABOVE_TIP + WRIST_HALF[2]
        base_col = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=WRIST_HALF,
            collisionFramePosition=(0, 0, wrist_z),
            physicsClientId=c,
        )
        base_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=WRIST_HALF,
            visualFramePosition=(0, 0, wrist_z),
            rgbaColor=GREY,
            physicsClientId=c,
        )
        jaw_col = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=JAW_HALF,
            collisionFramePosition=(0, 0, -JAW_HALF[2]),
            physicsClientId=c,
        )
        jaw_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=JAW_HALF,
            visualFramePosition=(0, 0, -JAW_HALF[2]),
            rgbaColor=DARK,
            physicsClientId=c,
        )
        self.body = p.createMultiBody(
            baseMass=0.05,
            baseCollisionShapeIndex=base_col,
            baseVisualShapeIndex=base_vis,
            basePosition=INITIAL_TIP,
            baseInertialFramePosition=(0, 0, 0),  # base frame = COM = tip (PyBullet reports COM)
            linkMasses=[0.005, 0.005],
            linkCollisionShapeIndices=[jaw_col, jaw_col],
            linkVisualShapeIndices=[jaw_vis, jaw_vis],
            linkPositions=[(0, JAW_PIVOT_Y, PIVOT_ABOVE_TIP), (0, -JAW_PIVOT_Y, PIVOT_ABOVE_TIP)],
            linkOrientations=[(0, 0, 0, 1)] * 2,
            linkInertialFramePositions=[(0, 0, -JAW_HALF[2])] * 2,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_REVOLUTE] * 2,
            linkJointAxis=[(1, 0, 0)] * 2,
            physicsClientId=c,
        )
        for link in (-1, 0, 1):
            p.changeDynamics(
                self.body,
                link,
                lateralFriction=1.0,
                linearDamping=0.0,
                angularDamping=0.0,
                physicsClientId=c,
            )
        p.changeDynamics(
            self.body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c
        )
        self.jaw_links = (0, 1)
        shaft_vis = prism_visual(c, regular_polygon(SHAFT_RADIUS, 8), SHAFT_LENGTH / 2, GREY)
        self.shaft = p.createMultiBody(0, -1, shaft_vis, physicsClientId=c)
        self.drive = p.createConstraint(
            self.body,
            -1,
            -1,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            (0, 0, 0),
            INITIAL_TIP,
            physicsClientId=c,
        )
        self.target = INITIAL_TIP.copy()
        self.yaw = 0.0
        self.jaw_open = True

    def reset(self, tip: np.ndarray, yaw: float, jaw_open: bool) -> None:
        """Teleport to a pose (used at episode reset only)."""
        c = self.client
        p.resetBasePositionAndOrientation(self.body, tip, yaw_quat(yaw), physicsClientId=c)
        p.resetBaseVelocity(self.body, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        angle = JAW_OPEN if jaw_open else JAW_CLOSED
        p.resetJointState(self.body, 0, angle, 0.0, physicsClientId=c)
        p.resetJointState(self.body, 1, -angle, 0.0, physicsClientId=c)
        self.target = np.array(tip, dtype=np.float64)
        self.yaw = float(yaw)
        self.command(self.target, self.yaw, jaw_open)

    def command(self, tip: np.ndarray, yaw: float, jaw_open: bool) -> None:
        """Set the targets reached during the next physics step."""
        c = self.client
        self.target, self.yaw, self.jaw_open = tip, yaw, jaw_open
        p.changeConstraint(
            self.drive,
            jointChildPivot=tip,
            jointChildFrameOrientation=yaw_quat(yaw),
            maxForce=TOOL_FORCE,
            physicsClientId=c,
        )
        angle = JAW_OPEN if jaw_open else JAW_CLOSED
        p.setJointMotorControlArray(
            self.body,
            [0, 1],
            p.POSITION_CONTROL,
            targetPositions=[angle, -angle],
            forces=[JAW_FORCE, JAW_FORCE],
            physicsClientId=c,
        )
        self._aim_shaft(tip)

    def spring_open(self) -> None:
        """Open the jaws at once (the perturbation that breaks a grasp)."""
        for joint, sign in ((0, 1.0), (1, -1.0)):
            p.resetJointState(self.body, joint, sign * JAW_OPEN, 0.0, physicsClientId=self.client)
        self.command(self.target, self.yaw, True)

    def _aim_shaft(self, tip: np.ndarray) -> None:
        # The shaft leaves the wrist top towards the RCM (and beyond it).
        top = tip + np.array([0.0, 0.0, PIVOT_ABOVE_TIP + 2 * WRIST_HALF[2]])
        axis = RCM - top
        axis /= np.linalg.norm(axis)
        center = top + axis * (SHAFT_LENGTH / 2)
        # Rotate +z onto axis.
        rot_axis = np.cross((0.0, 0.0, 1.0), axis)
        s = np.linalg.norm(rot_axis)
        angle = math.atan2(s, axis[2])
        q = (
            (*(rot_axis / s * math.sin(angle / 2)), math.cos(angle / 2))
            if s > 1e-9
            else (0, 0, 0, 1)
        )
        p.resetBasePositionAndOrientation(self.shaft, center, q, physicsClientId=self.client)

    def clip_tip(self, tip: np.ndarray) -> np.ndarray:
        """Clip a commanded tip position so that its pivot stays in SurRoL's clip box."""
        return np.clip(tip + PIVOT_OFFSET, CLIP_LOW, CLIP_HIGH) - PIVOT_OFFSET

    def tip_pose(self) -> tuple[np.ndarray, float]:
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        yaw = p.getEulerFromQuaternion(orn)[2]
        return np.array(pos), yaw

    def jaw_angle(self) -> float:
        return p.getJointState(self.body, 0, physicsClientId=self.client)[0]
