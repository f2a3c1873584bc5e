"""Writing frames to PNG / MP4 (used by the oracle and render commands)."""

from __future__ import annotations

import os

import numpy as np


def write_video(path: str, frames: list[np.ndarray], fps: int = 10) -> None:
    import imageio.v2 as imageio

    if not path.endswith(".mp4"):
        raise ValueError(f"video path {path!r} must end in .mp4")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    # macro_block_size=1 keeps odd sizes; yuv420p plays everywhere.
    with imageio.get_writer(path, fps=fps, macro_block_size=1) as w:
        for f in frames:
            w.append_data(np.asarray(f, dtype=np.uint8))


def write_png(path: str, image: np.ndarray, scale: int = 1) -> None:
    import imageio.v2 as imageio

    img = np.asarray(image, dtype=np.uint8)
    if scale > 1:  # nearest-neighbour upscaling for eyeballing 64 x 64 images
        img = img.repeat(scale, axis=0).repeat(scale, axis=1)
    imageio.imwrite(path, img)
