"""PegTransfer observations: the `state` vector, the `rgb` view and DSA4-depth (see dsa.py).

`Observer` owns the camera, the per-episode depth windows, the domain randomisation and the
image noise; it reads the simulator state through the env's attributes.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
from gymnasium import spaces

from s2hwm.envs import dsa, scene
from s2hwm.envs.tool import WORKSPACE_HIGH, WORKSPACE_LOW

OBS_MODES = ("dsa4", "rgb", "state")
STATE_DIM = 20
WS_CENTER = (WORKSPACE_LOW + WORKSPACE_HIGH) / 2
_UNIT_CUBE = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
WS_CORNERS = WORKSPACE_LOW + _UNIT_CUBE * (WORKSPACE_HIGH - WORKSPACE_LOW)
# randomize: GAS's camera noise (its dvrk_cam_setting): pitch +-10 deg, up vector tilted +-5 deg
# (a roll; GAS also draws +-11 deg of roll but never applies it), target xy +-0.01 x S, distance
# +-0.05 x S against its 0.8 x S, i.e. +-6.25% of ours.
PITCH_JITTER = math.radians(10.0)
UP_JITTER = math.radians(5.0)
TARGET_JITTER = 0.01 * scene.SCALE
DISTANCE_JITTER = 0.05 / 0.8
WINDOW_JITTER = 0.1  # randomize: width x U(1 -+ 0.1), centre +- 0.1 x width (GAS)


def observation_space(mode: str) -> spaces.Box:
    if mode == "dsa4":
        return spaces.Box(0, 255, (4, 64, 64), np.uint8)
    if mode == "rgb":
        return spaces.Box(0, 255, (3, 64, 64), np.uint8)
    if mode == "state":
        return spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
    raise ValueError(f"unknown obs {mode!r}; allowed: {', '.join(OBS_MODES)}")


def state_vector(env) -> np.ndarray:
    """float32 [20]: tip - workspace centre (3), sin/cos tip yaw (2), jaw flag and angle (2),
    block - centre (3), sin/cos 3 x block yaw and its up-axis z (3), block - tip (3),
    goal - centre (3), grasp flag (1)."""
    rot = np.array(p.getMatrixFromQuaternion(env.block_orn)).reshape(3, 3)
    block_yaw = math.atan2(rot[1, 0], rot[0, 0])
    v = np.concatenate(
        [
            env.tip_pos - WS_CENTER,
            [math.sin(env.tip_yaw), math.cos(env.tip_yaw)],
            [1.0 if env.jaw_open else -1.0, env.tool.jaw_angle() / math.radians(20)],
            env.block_pos - WS_CENTER,
            [math.sin(3 * block_yaw), math.cos(3 * block_yaw), rot[2, 2]],
            env.block_pos - env.tip_pos,
            env.goal_position - WS_CENTER,
            [1.0 if env.held else 0.0],
        ]
    )
    return v.astype(np.float32)


class Observer:
    def __init__(self, client: int, mode: str, randomize: bool, image_noise: bool | None = None):
        self.mode, self.randomize = mode, randomize
        self.image_noise = randomize if image_noise is None else image_noise
        self.camera = dsa.Camera(client)
        self.noise = dsa.ImageNoise()
        self.zoom_width, self.zoom_shift = dsa.ZOOM_DEPTH_WIDTH, 0.0
        self.global_range = self.camera.depth_range(WS_CORNERS)

    def new_episode(self, rng: np.random.Generator) -> None:
        """Camera pose and depth windows; jittered per episode only with randomize=True."""
        target, pitch, dist, up = dsa.TARGET.copy(), dsa.PITCH, dsa.CAMERA_DISTANCE, (0, 0, 1)
        self.zoom_width, self.zoom_shift = dsa.ZOOM_DEPTH_WIDTH, 0.0
        if self.randomize:
            pitch += rng.uniform(-PITCH_JITTER, PITCH_JITTER)
            tilt = rng.uniform(-UP_JITTER, UP_JITTER)
            up = (0.0, math.sin(tilt), math.cos(tilt))
            target[:2] += rng.uniform(-TARGET_JITTER, TARGET_JITTER, 2)
            dist *= 1 + rng.uniform(-DISTANCE_JITTER, DISTANCE_JITTER)
            self.zoom_width *= rng.uniform(1 - WINDOW_JITTER, 1 + WINDOW_JITTER)
            self.zoom_shift = rng.uniform(-WINDOW_JITTER, WINDOW_JITTER) * self.zoom_width
        eye = target + dist * np.array([math.cos(pitch), 0.0, math.sin(pitch)])
        self.camera.set_pose(eye, target, up)
        lo, hi = self.camera.depth_range(WS_CORNERS)
        if self.randomize:
            w = (hi - lo) * rng.uniform(1 - WINDOW_JITTER, 1 + WINDOW_JITTER)
            mid = (hi + lo) / 2 + rng.uniform(-WINDOW_JITTER, WINDOW_JITTER) * (hi - lo)
            lo, hi = mid - w / 2, mid + w / 2
        self.global_range = (lo, hi)

    def observe(self, env, rng: np.random.Generator) -> np.ndarray:
        if self.mode == "state":
            return state_vector(env)
        if self.mode == "rgb":
            return np.ascontiguousarray(env.render_rgb().transpose(2, 0, 1))
        return self.dsa4(env, rng=rng if self.image_noise else None)

    def dsa4(
        self, env, debug: dict | None = None, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """uint8 [4, 64, 64]; fills `debug` with intermediate images if given. With `rng`, GAS's
        image noise is applied at render resolution (3 x 64) before area downsampling."""
        if rng is not None:
            return self._noisy_dsa4(env, rng)
        ndc, window, gdepth, zdepth, masks, px, ch0, zlo, zhi = self._views(env, None)
        gripper_block = masks["tip"] | masks["base"] | masks["block"]
        ch1 = dsa.zoom_depth_channel(zdepth, gripper_block, zlo, zhi)
        ch2 = dsa.mask_id_channel(masks)
        ch3 = dsa.depth_to_uint8(gdepth, *self.global_range)
        if debug is not None:
            debug.update(
                tip_ndc=ndc[0],
                window=window,
                masks=masks,
                zoom_depth=zdepth,
                global_depth=gdepth,
                zoom_range=(zlo, zhi),
                global_range=self.global_range,
                tip_px=px[0],
            )
        return np.stack([ch0, ch1, ch2, ch3])

    def _views(self, env, size: int | None):
        """What both DSA4 paths render and derive: projections of tip, block and goal peg top,
        the zoom window, the global and zoom depth, the zoom's class masks, the spotlight
        channel and the zoom depth range. size: render size (None: the camera's own)."""
        cam = self.camera
        goal_top = env.goal_position.copy()
        goal_top[2] = scene.PEG_TOP
        ndc, depth = cam.project(np.stack([env.tip_pos, env.block_pos, goal_top]))
        window = cam.zoom_window(ndc[0])
        render = {} if size is None else {"size": size}
        _, gdepth, _ = cam.render(**render)
        _, zdepth, zseg = cam.render_zoom(ndc[0], **render)
        ids = {
            "tool": env.tool.body,
            "shaft": env.tool.shaft,
            "block": env.target,
            "goal": env.pegs[env.goal_peg],
        }
        masks = dsa.mask_classes(zseg, ids)
        px = cam.ndc_to_pixel(ndc)
        ch0 = dsa.spotlight_channel(
            cam.size, window, {"tip": px[0], "block": px[1], "goal": px[2]}, env.jaw_open
        )
        center = depth[0] + self.zoom_shift
        zlo, zhi = center - self.zoom_width / 2, center + self.zoom_width / 2
        return ndc, window, gdepth, zdepth, masks, px, ch0, zlo, zhi

    def _noisy_dsa4(self, env, rng: np.random.Generator) -> np.ndarray:
        k = dsa.NOISE_RENDER_SCALE
        _, _, gdepth, zdepth, masks, _, ch0, zlo, zhi = self._views(env, self.camera.size * k)
        zfull = dsa.zoom_depth_channel(zdepth, np.ones_like(masks["tip"]), zlo, zhi)
        zfull = self.noise.depth(zfull, rng)
        cut = self.noise.cutouts(masks, rng, zfull.shape)
        masks = {name: m & ~cut for name, m in masks.items()}
        gripper_block = masks["tip"] | masks["base"] | masks["block"]
        ch1 = np.where(gripper_block, zfull, 0).astype(np.uint8)
        ch2 = dsa.mask_id_channel(masks)
        gfull = self.noise.depth(dsa.depth_to_uint8(gdepth, *self.global_range), rng)
        gfull[self.noise.cutouts({}, rng, gfull.shape)] = 0
        out = [dsa.area_downsample(c, k) for c in (ch1, ch2, gfull)]
        return np.stack([ch0, *(np.clip(np.round(c), 0, 255).astype(np.uint8) for c in out)])
