"""Camera and the DSA4-depth observation (docs/design.md §1).

Per step we render at most twice at 64 x 64 with TinyRenderer (no shadows): one global view
(RGB + depth) and one zoomed view (depth + segmentation). The zoomed view uses an off-axis
projection of the *same* camera whose frustum is the spotlight window, so it equals cropping a
high-resolution render around the gripper tip, at 1/0.3 the resolution of the global view.

Channels (uint8, 64 x 64):
  0 global spotlight: the zoom window painted ZOOM_VALUE, plus squares (0.15 x side) at the image
    positions of the gripper tip, target block and goal peg (values summed), plus a 6 x 6 patch
    in the bottom-right corner showing the jaw state; no task-stage patch.
  1 zoomed depth, masked to the gripper (tip + base) and the target block; near is bright.
    Window: ZOOM_DEPTH_WIDTH centred on the gripper tip's depth; masked pixels map to 1..255,
    everything else is 0.
  2 zoomed mask ids (MASK_VALUES: gripper tip, gripper base, block, goal peg).
  3 global depth over the workspace depth range (computed from the workspace and board
    corners); near is bright, outside the range clipped.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

IMAGE_SIZE = 64
ZOOM_FRACTION = 0.3  # zoom window side / image side (GAS)
SPOT_FRACTION = 0.15  # spotlight square side / image side (GAS)
ZOOM_VALUE = 30
SPOT_VALUES = {"tip": 120, "block": 70, "goal": 45}
JAW_PATCH = {True: 255, False: 128}  # open / closed
PATCH = 6
MASK_VALUES = {"tip": 255, "base": 170, "block": 100, "goal": 50}
ZOOM_DEPTH_WIDTH = 0.2  # world units (40 mm unscaled)

# SurRoL's camera direction (looking along -x, 30 deg down, FOV 45 deg), moved back so that
# the whole board and workspace fit a square image (SurRoL's frame is 4:3 and closer).
PITCH = math.radians(30.0)
TARGET = np.array([2.72, 0.0, 3.55])
CAMERA_DISTANCE = 1.0  # the whole workspace box fits the 45 deg square view
EYE = TARGET + CAMERA_DISTANCE * np.array([math.cos(PITCH), 0.0, math.sin(PITCH)])
FOV = 45.0
NEAR, FAR = 0.1, 4.0


def _mat(m: tuple[float, ...]) -> np.ndarray:
    # PyBullet matrices are column-major 16-tuples.
    return np.array(m, dtype=np.float64).reshape(4, 4).T


class Camera:
    """A fixed pinhole camera with cached view/projection matrices."""

    def __init__(self, client: int, size: int = IMAGE_SIZE):
        self.client = client
        self.size = size
        self.set_pose(EYE, TARGET)

    def set_pose(self, eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> None:
        self.eye, self.target = np.asarray(eye, float), np.asarray(target, float)
        self.view = p.computeViewMatrix(self.eye, self.target, tuple(up))
        self.proj = p.computeProjectionMatrixFOV(FOV, 1.0, NEAR, FAR)
        self._view = _mat(self.view)
        self._vp = _mat(self.proj) @ self._view
        self.top = NEAR * math.tan(math.radians(FOV) / 2)  # near-plane half height (= width)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N, 3] -> NDC xy [N, 2] (x right, y up, [-1, 1] in view) and depth [N]."""
        h = np.concatenate([points, np.ones((len(points), 1))], axis=1)
        clip = h @ self._vp.T
        ndc = clip[:, :2] / clip[:, 3:4]
        depth = -(h @ self._view.T)[:, 2]
        return ndc, depth

    def ndc_to_pixel(self, ndc: np.ndarray) -> np.ndarray:
        """NDC [N, 2] -> (row, col) float pixel coordinates [N, 2]."""
        col = (ndc[:, 0] + 1) / 2 * self.size
        row = (1 - ndc[:, 1]) / 2 * self.size
        return np.stack([row, col], axis=1)

    def depth_from_buffer(self, buf: np.ndarray) -> np.ndarray:
        return NEAR * FAR / (FAR - buf * (FAR - NEAR))

    def render(self, size: int | None = None, seg: bool = False):
        """Full view -> (rgb [H, W, 3] uint8, metric depth [H, W], seg or None)."""
        return self._render(self.proj, size or self.size, seg)

    def zoom_window(self, center_ndc: np.ndarray) -> np.ndarray:
        """Window centre in NDC, clipped so the window stays inside the image."""
        half = ZOOM_FRACTION
        return np.clip(center_ndc, -1 + half, 1 - half)

    def render_zoom(self, center_ndc: np.ndarray, size: int | None = None, seg: bool = True):
        """Off-axis view of the window of half-size ZOOM_FRACTION (NDC) around `center_ndc`."""
        cx, cy = self.zoom_window(center_ndc)
        half, t = ZOOM_FRACTION, self.top
        proj = p.computeProjectionMatrix(
            (cx - half) * t, (cx + half) * t, (cy - half) * t, (cy + half) * t, NEAR, FAR
        )
        return self._render(proj, size or self.size, seg)

    def _render(self, proj, size: int, seg: bool):
        flags = p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if seg else p.ER_NO_SEGMENTATION_MASK
        _, _, rgb, buf, segm = p.getCameraImage(
            size,
            size,
            self.view,
            proj,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(size, size, 4)[..., :3]
        depth = self.depth_from_buffer(np.asarray(buf, dtype=np.float64).reshape(size, size))
        return rgb, depth, (np.asarray(segm).reshape(size, size) if seg else None)

    def depth_range(self, points: np.ndarray) -> tuple[float, float]:
        d = self.project(points)[1]
        return float(d.min()), float(d.max())


def depth_to_uint8(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Metric depth -> uint8, near (lo) bright = 255, far (hi) = 0, clipped."""
    v = (hi - depth) * (255.0 / (hi - lo))
    return np.clip(v, 0, 255).astype(np.uint8)


def paint_square(img: np.ndarray, row: float, col: float, side: int, value: int) -> None:
    """Add `value` to a side x side square centred at (row, col), saturating at 255."""
    r0, c0 = int(round(row - side / 2)), int(round(col - side / 2))
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r0 + side, img.shape[0]), min(c0 + side, img.shape[1])
    if r1 > r0 and c1 > c0:
        block = img[r0:r1, c0:c1].astype(np.int32) + value
        img[r0:r1, c0:c1] = np.minimum(block, 255)


def spotlight_channel(
    size: int, window_ndc: np.ndarray, spots_px: dict[str, np.ndarray], jaw_open: bool
) -> np.ndarray:
    """Channel 0: zoom window, spotlight squares and the jaw patch."""
    img = np.zeros((size, size), np.uint8)
    (r, c) = ((1 - window_ndc[1]) / 2 * size, (window_ndc[0] + 1) / 2 * size)
    side = int(round(ZOOM_FRACTION * size))
    paint_square(img, r, c, side, ZOOM_VALUE)
    spot = int(round(SPOT_FRACTION * size))
    for name, (row, col) in spots_px.items():
        paint_square(img, row, col, spot, SPOT_VALUES[name])
    img[-PATCH:, -PATCH:] = JAW_PATCH[bool(jaw_open)]
    return img


def mask_classes(seg: np.ndarray, ids: dict[str, int]) -> dict[str, np.ndarray]:
    """Segmentation (object + link index) -> boolean masks for tip, base, block, goal."""
    obj = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
    link = np.where(seg >= 0, (seg >> 24) - 1, -2)
    tool = obj == ids["tool"]
    return {
        "tip": tool & (link >= 0),
        "base": (tool & (link == -1)) | (obj == ids["shaft"]),
        "block": obj == ids["block"],
        "goal": obj == ids["goal"],
    }


def mask_id_channel(masks: dict[str, np.ndarray]) -> np.ndarray:
    img = np.zeros(masks["tip"].shape, np.uint8)
    for name in ("goal", "block", "base", "tip"):  # later names win where masks overlap
        img[masks[name]] = MASK_VALUES[name]
    return img


def zoom_depth_channel(depth: np.ndarray, mask: np.ndarray, lo: float, hi: float) -> np.ndarray:
    v = np.clip((hi - depth) * (254.0 / (hi - lo)) + 1, 1, 255).astype(np.uint8)
    return np.where(mask, v, 0).astype(np.uint8)


NOISE_RENDER_SCALE = 3  # with noise on, render at 3 x 64 and area-downsample after the noise


def area_downsample(img: np.ndarray, k: int) -> np.ndarray:
    """Mean over k x k blocks (cv2's INTER_AREA for an integer factor)."""
    h, w = img.shape[0] // k, img.shape[1] // k
    return img[: h * k, : w * k].reshape(h, k, w, k).astype(np.float32).mean(axis=(1, 3))


class ImageNoise:
    """GAS's ImageNoise wrapper, applied at render resolution (before area downsampling).

    On the uint8 depth images: salt and pepper (5% of the pixels, half set to 1 and half to 0,
    as GAS writes them), uniform integer noise in [-1, 1], a 3 x 3 Gaussian blur (sigma 0.8).
    Then cut-outs on the depth images and the masks together: 2-8 filled circles (radius
    0.01-0.2 x half the side) and 2-10 rectangles (0.1-0.2 x the side), kept only if every
    non-empty mask keeps at least 60% of its pixels (GAS's cutout_all_amount_range), with up
    to 3 tries.
    """

    def __init__(self, salt_pepper: float = 0.05, min_mask_kept: float = 0.6, tries: int = 3):
        self.salt_pepper = salt_pepper
        self.min_mask_kept = min_mask_kept
        self.tries = tries

    def depth(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = img.copy().reshape(-1)
        n = int(math.ceil(self.salt_pepper * x.size / 2))
        x[rng.integers(0, x.size, n)] = 1
        x[rng.integers(0, x.size, n)] = 0
        x = x.reshape(img.shape).astype(np.float32)
        x = np.clip(x + rng.integers(-1, 2, size=x.shape), 0, 255)
        k = np.exp(-np.array([1.0, 0.0, 1.0]) / (2 * 0.8**2))
        k /= k.sum()
        pad = np.pad(x, 1, mode="edge")
        x = k[0] * pad[:-2] + k[1] * pad[1:-1] + k[2] * pad[2:]
        x = k[0] * x[:, :-2] + k[1] * x[:, 1:-1] + k[2] * x[:, 2:]
        return np.clip(np.round(x), 0, 255).astype(np.uint8)

    def cutout_mask(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """Boolean [H, W]: True where the cut-outs fall."""
        h, w = shape
        rows, cols = np.mgrid[0:h, 0:w]
        cut = np.zeros(shape, bool)
        for _ in range(int(rng.integers(2, 9))):
            r = rng.uniform(0.01, 0.2) * min(h, w) / 2
            cr, cc = rng.uniform(0, h), rng.uniform(0, w)
            cut |= (rows - cr) ** 2 + (cols - cc) ** 2 <= r * r
        for _ in range(int(rng.integers(2, 11))):
            rh, rw = rng.uniform(0.1, 0.2) * h, rng.uniform(0.1, 0.2) * w
            cr, cc = rng.uniform(0, h), rng.uniform(0, w)
            cut |= (np.abs(rows - cr) <= rh / 2) & (np.abs(cols - cc) <= rw / 2)
        return cut

    def cutouts(
        self, masks: dict[str, np.ndarray], rng: np.random.Generator, shape: tuple[int, int]
    ) -> np.ndarray:
        """A cut-out pattern that keeps enough of every mask (all False if none does)."""
        for _ in range(self.tries):
            cut = self.cutout_mask(shape, rng)
            if all(
                m.sum() == 0 or (m & ~cut).sum() >= self.min_mask_kept * m.sum()
                for m in masks.values()
            ):
                return cut
        return np.zeros(shape, bool)
