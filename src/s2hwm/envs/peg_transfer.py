"""PegTransfer (SurRoL re-creation) as a Gymnasium environment: task, settings, grasp rule.

Settings: single (one transfer, 300 steps), repeat (two transfers, a new goal peg after the
first, 800 steps), perturb (repeat, and during the second transfer the grasp is broken at a
random carried step so the block drops).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pybullet as p
from gymnasium.error import ResetNeeded

from s2hwm.envs import dsa, observations, scene
from s2hwm.envs.actions import (
    ACTION_MODES,
    POS_STEP,
    YAW_STEP,
    action_space,
    check_action,
    discrete_to_continuous,
)
from s2hwm.envs.observations import OBS_MODES
from s2hwm.envs.phases import CLEAR_Z, NEAR_BLOCK, phase_label
from s2hwm.envs.tool import (
    INITIAL_TIP,
    PIVOT_OFFSET,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    YAW_LIMIT,
    Tool,
)


@dataclass(frozen=True)
class Setting:
    transfers: int
    max_steps: int
    drop: bool


SETTINGS = {
    "single": Setting(transfers=1, max_steps=300, drop=False),
    "repeat": Setting(transfers=2, max_steps=800, drop=False),
    "perturb": Setting(transfers=2, max_steps=800, drop=True),
}

SUBSTEP_SECONDS = 1 / 240
SUBSTEPS = 48  # one env step = 48 substeps of 1/240 s = 0.2 s (SurRoL)
SOLVER_ITERATIONS = 50
SETTLE_SECONDS = 0.25
GOAL_XY_TOL = 0.025  # SurRoL's success tolerances (world units)
GOAL_Z_TOL = 0.02
STILL_SPEED = 0.02  # block speed (world units / s) counted as still
STILL_STEPS = 3  # consecutive still steps for a placement to count
# SurRoL's PegTransfer._meet_contact_constraint_requirement: the grasp is welded once friction
# alone has lifted the block centre above goal z + 0.01 x S, the goal z being the pegs'
# mid-height: 0.069 above a resting block, about 7 discrete z+ steps.
WELD_Z = scene.PEG_Z + 0.01 * scene.SCALE
WELD_MIN_UP = math.cos(math.radians(10.0))  # ours: no weld while the block tilts > 10 deg
GRASP_FORCE = 20.0  # SurRoL's grasp constraint max force
START_MIN_Z = scene.PEG_TOP + 0.02  # random start: the open jaws' ends clear the pegs
DROP_WINDOW = (1, 10)  # perturb: the grasp breaks at this (uniform) carried step, or later
DROP_PEG_CLEARANCE = scene.PEG_RADIUS + 0.005  # ... once no peg stands under the block's footprint


class PegTransferEnv(gym.Env):
    """Surgical peg transfer with a PSM-like tool; see docs/envs.md.

    Args:
      setting: "single" | "repeat" | "perturb".
      obs: "dsa4" (uint8 [4, 64, 64]) | "rgb" (uint8 [3, 64, 64]) | "state" (float32 [20]).
      action_mode: "discrete" (Discrete(9), GAS) | "continuous" (Box(-1, 1, (5,)), SurRoL).
      seed: used by the first reset() that is not given a seed.
      randomize: per-episode domain randomisation: GAS's camera jitter (dsa4, rgb) and depth-
        window jitter (dsa4); with image_noise=None also GAS's image noise.
      image_noise: GAS's per-step image noise on the dsa4 channels (blur, grey-level noise, salt
        and pepper, cut-outs at render resolution). None (default): on exactly when randomize
        is; True keeps it without the domain randomisation, e.g. in evaluation as GAS does
        (its dr_scale_eval 1); False turns it off.
      shaping: add GAS's dense terms (step, workspace-limit, slide, out-of-window penalties).
      virtual_clutch: ignore the agent's actions for this many first steps (GAS: 6).
      action_noise: uniform noise of this amplitude on the continuous action (GAS: 0.04).
      max_steps: override the setting's step limit.
      render_mode: None or "rgb_array" (render() returns a 256 x 256 view).
      random_start: GAS's random tool start pose (else SurRoL's fixed one).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        setting: str = "single",
        obs: str = "dsa4",
        action_mode: str = "discrete",
        seed: int | None = None,
        randomize: bool = False,
        shaping: bool = False,
        virtual_clutch: int = 0,
        action_noise: float = 0.0,
        max_steps: int | None = None,
        render_mode: str | None = None,
        random_start: bool = True,
        image_noise: bool | None = None,
    ):
        if setting not in SETTINGS:
            raise ValueError(f"unknown setting {setting!r}; allowed: {', '.join(SETTINGS)}")
        if obs not in OBS_MODES:
            raise ValueError(f"unknown obs {obs!r}; allowed: {', '.join(OBS_MODES)}")
        if action_mode not in ACTION_MODES:
            raise ValueError(
                f"unknown action_mode {action_mode!r}; allowed: {', '.join(ACTION_MODES)}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None, 'rgb_array'")
        if virtual_clutch < 0 or action_noise < 0:
            raise ValueError("virtual_clutch and action_noise must be >= 0")
        self.setting_name = setting
        self.setting = SETTINGS[setting]
        if max_steps is not None and (
            isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1
        ):
            raise ValueError(
                f"max_steps {max_steps!r} is not a positive integer; allowed: an int >= 1, or "
                f"None for the setting's limit ({self.setting.max_steps})"
            )
        self.max_steps = int(self.setting.max_steps if max_steps is None else max_steps)
        self.obs_mode, self.action_mode = obs, action_mode
        self.randomize, self.shaping = bool(randomize), bool(shaping)
        self.virtual_clutch, self.action_noise = int(virtual_clutch), float(action_noise)
        self.render_mode = render_mode
        self.random_start = bool(random_start)
        if image_noise is not None and not isinstance(image_noise, bool | np.bool_):
            raise ValueError(
                f"image_noise {image_noise!r} is not a bool; allowed: None, True, False"
            )
        self.image_noise = self.randomize if image_noise is None else bool(image_noise)
        self._init_seed = seed
        self.action_space = action_space(action_mode)
        self.observation_space = observations.observation_space(obs)
        self._build_world()
        # A throw-away first reset: the solver warm-starts from the previous step, so the very
        # first episode of a fresh world would differ (~1e-8) from the same seed played later.
        self.reset(seed=0)
        self._np_random = None  # the next unseeded reset draws fresh entropy again
        self._needs_reset = True

    # ----------------------------------------------------------------- world construction
    def _build_world(self) -> None:
        self.client = c = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=SUBSTEP_SECONDS,
            numSolverIterations=SOLVER_ITERATIONS,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        self._substeps = 1
        self.board, self.pegs = scene.create_board_and_pegs(c)
        self.blocks = [scene.create_block(c, scene.TARGET_RGBA)]
        self.blocks += [scene.create_block(c, scene.DISTRACTOR_RGBA) for _ in range(3)]
        self.target = self.blocks[0]
        self.tool = Tool(c)  # collides with the board, the pegs and the blocks (SurRoL)
        self.goal_marker = scene.create_goal_marker(c)
        self.observer = observations.Observer(c, self.obs_mode, self.randomize, self.image_noise)
        self.camera = self.observer.camera
        self._grasp_cid: int | None = None

    def close(self) -> None:
        if getattr(self, "client", None) is not None:
            p.disconnect(self.client)
            self.client = None

    # ----------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._init_seed is not None:
            seed, self._init_seed = self._init_seed, None
        super().reset(seed=seed)
        rng = self.np_random
        c = self.client
        self._release_grasp()
        # Park the moving bodies apart (awake, so that the move reaches the broadphase) and
        # refresh collision detection, so that old contacts do not carry into the episode.
        for k, body in enumerate([*self.blocks, self.tool.body]):
            p.changeDynamics(
                body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=c
            )
            p.resetBasePositionAndOrientation(body, (0, 0, 20 + k), (0, 0, 0, 1), physicsClientId=c)
        p.performCollisionDetection(physicsClientId=c)
        # SurRoL's randomisation: goal on pegs 0-5, the four blocks on pegs 6-11, yaw +-30 deg.
        self.goal_peg = int(rng.integers(6))
        sources = rng.permutation(np.arange(6, 12))[:4]
        yaws = rng.uniform(-math.pi / 6, math.pi / 6, size=4)
        self.block_pegs = [int(s) for s in sources]
        for block, peg, yaw in zip(self.blocks, sources, yaws):
            x, y = scene.PEG_XY[peg]
            p.resetBasePositionAndOrientation(
                block,
                (x, y, scene.BLOCK_REST_Z + 0.002),
                (0, 0, math.sin(yaw / 2), math.cos(yaw / 2)),
                physicsClientId=c,
            )
            p.resetBaseVelocity(block, (0, 0, 0), (0, 0, 0), physicsClientId=c)
            p.changeDynamics(
                block, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=c
            )
        self.tool.reset(*self._start_pose(rng), jaw_open=True)
        self._simulate(int(round(SETTLE_SECONDS / SUBSTEP_SECONDS)))
        for block in self.blocks:  # resting blocks sleep until the tool touches them
            p.changeDynamics(block, -1, activationState=p.ACTIVATION_STATE_SLEEP, physicsClientId=c)
        self.observer.new_episode(rng)
        # Episode state.
        self.jaw_open = True
        self.steps = 0
        self.transfers_done = 0
        self.still_steps = 0
        self.activated = False
        self.lifted_clear = False
        self.carried_steps = 0
        self.dropped = False
        self.drop_step: int | None = None
        self._drop_after = int(rng.integers(DROP_WINDOW[0], DROP_WINDOW[1] + 1))
        self._needs_reset = False
        self._read_state()
        self.reached_block = False
        self._note_reached()
        return self._observation(), self._info()

    def _start_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """SurRoL's start (pivot at (x_min, y_max, z_max), yaw 0) or, with random_start, GAS's
        (PegTransferMod._env_setup): the pivot uniform in the middle half of the workspace on
        each axis and yaw uniform in +-162 deg, which with symmetric jaws is +-90 deg. Ours:
        the tip starts no lower than START_MIN_Z, so that the open jaws clear the pegs."""
        if not self.random_start:
            return INITIAL_TIP.copy(), 0.0
        mid, half = (WORKSPACE_LOW + WORKSPACE_HIGH) / 2, (WORKSPACE_HIGH - WORKSPACE_LOW) / 2
        tip = mid + rng.uniform(-0.5, 0.5, 3) * half - PIVOT_OFFSET
        tip[2] = max(tip[2], START_MIN_Z)
        return tip, float(rng.uniform(-YAW_LIMIT, YAW_LIMIT))

    # ----------------------------------------------------------------- step
    def step(self, action):
        if self._needs_reset:
            raise ResetNeeded(
                "step() called on a PegTransfer episode that has ended (terminated or "
                "truncated) or was never reset; call reset() first"
            )
        a = check_action(action, self.action_space)
        clutched = self.steps < self.virtual_clutch
        if clutched:
            # GAS's virtual clutch: the first steps' actions are ignored (jaw unchanged).
            vec = np.zeros(5)
            vec[4] = 1.0 if self.jaw_open else -1.0
        elif self.action_mode == "discrete":
            vec, self.jaw_open = discrete_to_continuous(a, self.jaw_open)
        else:
            vec = a.copy()
            self.jaw_open = bool(vec[4] >= 0)
        if self.action_noise > 0 and not clutched:
            vec[:4] += self.np_random.uniform(-self.action_noise, self.action_noise, 4)
            vec[:4] = np.clip(vec[:4], -1, 1)
        self.steps += 1

        # SurRoL's _set_action: the command is the *measured* pose plus the action (no
        # wind-up), the pivot clipped to the workspace with SurRoL's margins.
        raw = self.tip_pos + vec[:3] * POS_STEP
        tip = self.tool.clip_tip(raw)
        hit_limit = bool(np.any(tip != raw))
        yaw = float(np.clip(self.tip_yaw + vec[3] * YAW_STEP, -YAW_LIMIT, YAW_LIMIT))
        if self.jaw_open:
            self._release_grasp()
        else:
            self._activate()
        self.tool.command(tip, yaw, self.jaw_open)
        self._simulate(SUBSTEPS)
        self._read_state()
        self._update_grasp()
        self._maybe_drop()
        self._read_state()

        reward = 0.0
        terminated = False
        if self._placed():
            self.still_steps += 1
        else:
            self.still_steps = 0
        if self.still_steps >= STILL_STEPS:
            self.transfers_done += 1
            self.still_steps = 0
            reward += 1.0
            if self.transfers_done >= self.setting.transfers:
                terminated = True
            else:
                self._new_goal()
        self._note_reached()
        if self.shaping:
            reward += self._shaping(hit_limit)
        truncated = not terminated and self.steps >= self.max_steps
        self._needs_reset = terminated or truncated
        return self._observation(), reward, terminated, truncated, self._info()

    def _simulate(self, substeps: int) -> None:
        """Advance `substeps` x 1/240 s in one physics call (PyBullet's numSubSteps). Its
        left-over-time accumulator stays exactly 0 for these step sizes (0.2 / 48 and
        0.25 / 60 divide back exactly in double precision), so every call runs them all."""
        c = self.client
        if substeps != self._substeps:
            p.setPhysicsEngineParameter(
                fixedTimeStep=substeps * SUBSTEP_SECONDS, numSubSteps=substeps, physicsClientId=c
            )
            self._substeps = substeps
        p.stepSimulation(physicsClientId=c)

    # ----------------------------------------------------------------- task logic
    def _read_state(self) -> None:
        c = self.client
        pos, orn = p.getBasePositionAndOrientation(self.target, physicsClientId=c)
        self.block_pos, self.block_orn = np.array(pos), orn
        self.block_vel = np.array(p.getBaseVelocity(self.target, physicsClientId=c)[0])
        self.tip_pos, self.tip_yaw = self.tool.tip_pose()

    def _jaw_contacts(self) -> tuple[bool, bool]:
        c, tool = self.client, self.tool.body
        return tuple(
            len(p.getContactPoints(tool, self.target, link, physicsClientId=c)) > 0
            for link in self.tool.jaw_links
        )

    def _activate(self) -> None:
        """SurRoL's PsmEnv._activate (before the physics step, jaw commanded closed): the grasp
        activates when both jaw links touch the target block."""
        if not self.activated and all(self._jaw_contacts()):
            self.activated = True
            self.lifted_clear = False

    def _update_grasp(self) -> None:
        """SurRoL's PsmEnv._step_callback (after the physics step): an activated grasp is
        welded (a fixed constraint keeping the current relative pose) once friction alone has
        lifted the block above WELD_Z (ours: and the block is upright within 10 deg); a welded
        grasp is released when neither jaw touches the block. Opening the jaw releases it
        (see step)."""
        if not self.activated:
            return
        if self._grasp_cid is None:
            if self.block_pos[2] > WELD_Z and self.block_up_z() > WELD_MIN_UP:
                self._attach()
        elif not any(self._jaw_contacts()):
            self._release_grasp()
            return
        if self.block_pos[2] > scene.BLOCK_REST_Z + CLEAR_Z:
            self.lifted_clear = True

    def block_up_z(self) -> float:
        """z component of the target block's up axis (1 when upright)."""
        return float(p.getMatrixFromQuaternion(self.block_orn)[8])

    def _attach(self) -> None:
        c = self.client
        tpos, torn = p.getBasePositionAndOrientation(self.tool.body, physicsClientId=c)
        inv_pos, inv_orn = p.invertTransform(tpos, torn)
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, self.block_pos, self.block_orn)
        self._grasp_cid = p.createConstraint(
            self.tool.body,
            -1,
            self.target,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            rel_pos,
            (0, 0, 0),
            rel_orn,
            (0, 0, 0, 1),
            physicsClientId=c,
        )
        p.changeConstraint(self._grasp_cid, maxForce=GRASP_FORCE, physicsClientId=c)

    def _release_grasp(self) -> None:
        if self._grasp_cid is not None:
            p.removeConstraint(self._grasp_cid, physicsClientId=self.client)
            self._grasp_cid = None
        self.activated = False

    def body_position(self, body: int) -> np.ndarray:
        return np.array(p.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])

    @property
    def held(self) -> bool:
        """The grasp is active (both jaws closed on the block; welded or not yet)."""
        return self.activated

    @property
    def welded(self) -> bool:
        return self._grasp_cid is not None

    def _maybe_drop(self) -> None:
        """Perturb setting: once per episode, in the second transfer, break the grasp during
        the carry: from a random step (DROP_WINDOW) after the welded block has cleared the
        pegs, at the first step at which it is over the open board (no peg under its
        footprint), so that it lands flat on the board. The jaws spring open and the block
        falls (docs/envs.md: how often it lands upright)."""
        if not (self.setting.drop and self.transfers_done == 1 and not self.dropped):
            return
        if self._grasp_cid is None or not self._cleared_pegs():
            return
        self.carried_steps += 1
        if self.carried_steps >= self._drop_after and self._over_open_board():
            self._release_grasp()
            # The jaws spring open (and the held jaw flag with them), so the block falls.
            self.jaw_open = True
            self.tool.spring_open()
            self.dropped = True
            self.drop_step = self.steps
            self.reached_block = False

    def _cleared_pegs(self) -> bool:
        """The block's bottom face is above the peg tops and its centre over the board."""
        over_board = np.all(
            np.abs(self.block_pos[:2] - scene.BOARD_CENTER[:2]) < scene.BOARD_HALF[:2]
        )
        return bool(over_board and self.block_pos[2] - scene.BLOCK_HALF_H > scene.PEG_TOP)

    def _over_open_board(self) -> bool:
        """No peg stands under the block: every peg is DROP_PEG_CLEARANCE outside the block's
        triangular outline (corners not chamfered, so slightly conservative)."""
        return scene.footprint_peg_distance(self.block_pos, self.block_orn) > DROP_PEG_CLEARANCE

    def _placed(self) -> bool:
        if self.activated or not self.jaw_open:
            return False
        goal = self.goal_position
        d = self.block_pos - goal
        return bool(
            np.hypot(d[0], d[1]) < GOAL_XY_TOL
            and abs(d[2]) < GOAL_Z_TOL
            and np.linalg.norm(self.block_vel) < STILL_SPEED
        )

    def _note_reached(self) -> None:
        """Phase bookkeeping: the tool has come within NEAR_BLOCK of the block's grasp point
        in this transfer (since its start or since the drop)."""
        if np.linalg.norm(self.tip_pos - self.grasp_target()) < NEAR_BLOCK:
            self.reached_block = True

    def _new_goal(self) -> None:
        self.reached_block = False
        choices = [k for k in range(6) if k != self.goal_peg]
        self.goal_peg = int(choices[int(self.np_random.integers(len(choices)))])

    @property
    def goal_position(self) -> np.ndarray:
        x, y = scene.PEG_XY[self.goal_peg]
        return np.array([x, y, scene.BLOCK_REST_Z])

    def grasp_target(self) -> np.ndarray:
        """The wall grasp point nearest the tool (for phases and the oracle)."""
        pts, _ = scene.grasp_points(self.block_pos, self.block_orn)
        return pts[np.argmin(np.linalg.norm(pts - self.tip_pos, axis=1))]

    @property
    def phase(self) -> str:
        return phase_label(
            self.tip_pos,
            self.grasp_target(),
            self.block_pos,
            self.goal_position,
            self.welded,
            self.lifted_clear,
            self.reached_block,
        )

    def _shaping(self, hit_limit: bool) -> float:
        # GAS's dense terms (off by default): step cost, workspace limit, block sliding while
        # not grasped, target outside the zoom window.
        r = -0.001
        if hit_limit:
            r -= 0.01
        if not self.held and np.linalg.norm(self.block_vel[:2]) > 0.05:
            r -= 0.01
        ndc, _ = self.camera.project(np.stack([self.tip_pos, self.block_pos]))
        win = self.camera.zoom_window(ndc[0])
        if np.any(np.abs(ndc[1] - win) > dsa.ZOOM_FRACTION):
            r -= 0.005
        return r

    def _info(self) -> dict:
        return {
            "is_success": self.transfers_done >= self.setting.transfers,
            "transfers_done": self.transfers_done,
            "phase": self.phase,
            "grasped": self.held,
            "dropped": self.dropped,
            "goal_peg": self.goal_peg,
        }

    # ----------------------------------------------------------------- observations
    def state_vector(self) -> np.ndarray:
        return observations.state_vector(self)

    def dsa4(self, debug: dict | None = None) -> np.ndarray:
        """The four DSA4-depth channels; fills `debug` with intermediate images if given."""
        return self.observer.dsa4(self, debug)

    def _observation(self) -> np.ndarray:
        return self.observer.observe(self, self.np_random)

    def show_goal_marker(self, show: bool) -> None:
        """Put SurRoL's red goal sphere at the goal (the goal peg's mid-height) or park it out of
        view. It is drawn in RGB views only; DSA4 renders park it (GAS's DSA has no goal
        marker; DSA4 shows the goal peg through its own mask and spotlight)."""
        goal = (*scene.PEG_XY[self.goal_peg], scene.PEG_Z) if show else scene.MARKER_PARK
        p.resetBasePositionAndOrientation(
            self.goal_marker, goal, (0, 0, 0, 1), physicsClientId=self.client
        )

    def render_rgb(self, size: int | None = None) -> np.ndarray:
        """The global RGB view with the goal marker, uint8 [size, size, 3]."""
        self.show_goal_marker(True)
        try:
            return self.camera.render(size=size)[0]
        finally:
            self.show_goal_marker(False)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_rgb(256)
