"""Demo videos: one PegTransfer episode, RGB and DSA4 side by side, annotated.

Each frame shows the RGB view (left), the four DSA4 channels (right, 2 x 2) and a banner with
the step, the post-hoc phase label, the active manager code and the number of open context
gates. A frame where the manager accepted an update (an event boundary) gets a red border.
The agent is either the scripted oracle or a trained run's deterministic policy.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

PANEL = 256  # side of the RGB panel and of the 2 x 2 DSA4 grid, pixels
BANNER = 40  # banner height, pixels
DSA4_NAMES = ("spotlight", "zoom depth", "zoom masks", "scene depth")


def _resize_nearest(img: np.ndarray, size: int) -> np.ndarray:
    """img: [H, W, C] -> [size, size, C] by nearest-neighbour sampling."""
    h, w = img.shape[:2]
    rows = (np.arange(size) * h // size).clip(0, h - 1)
    cols = (np.arange(size) * w // size).clip(0, w - 1)
    return img[rows][:, cols]


def dsa4_grid(dsa4: np.ndarray, size: int = PANEL) -> np.ndarray:
    """dsa4: uint8 [4, 64, 64] -> grey RGB grid [size, size, 3] (channels 0 1 / 2 3)."""
    if dsa4.shape[0] != 4 or dsa4.ndim != 3:
        raise ValueError(f"dsa4 must be [4, H, W], got shape {tuple(dsa4.shape)}")
    half = size // 2
    tiles = [_resize_nearest(np.repeat(ch[:, :, None], 3, axis=2), half) for ch in dsa4]
    grid = np.concatenate(
        [np.concatenate(tiles[:2], axis=1), np.concatenate(tiles[2:], axis=1)], axis=0
    )
    grid[half - 1 : half + 1, :] = 255  # separators between channels
    grid[:, half - 1 : half + 1] = 255
    return grid


def compose_frame(
    rgb: np.ndarray,
    dsa4: np.ndarray,
    step: int,
    phase: str | None = None,
    code: int | None = None,
    gates_open: int | None = None,
    boundary: bool = False,
) -> np.ndarray:
    """rgb: uint8 [H, W, 3]; dsa4: uint8 [4, 64, 64] -> uint8 frame [BANNER + PANEL, 2 PANEL, 3]."""
    from PIL import Image, ImageDraw, ImageFont

    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be [H, W, 3], got shape {tuple(rgb.shape)}")
    body = np.concatenate([_resize_nearest(rgb, PANEL), dsa4_grid(dsa4)], axis=1)
    if boundary:
        body[:4], body[-4:], body[:, :4], body[:, -4:] = 0, 0, 0, 0
        body[:4, :, 0] = body[-4:, :, 0] = body[:, :4, 0] = body[:, -4:, 0] = 255
    frame = np.zeros((BANNER + PANEL, 2 * PANEL, 3), np.uint8)
    frame[BANNER:] = body
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=14)
    parts = [f"step {step:3d}", f"phase: {phase or '-'}"]
    if code is not None:
        parts.append(f"code {int(code):02d}")
    if gates_open is not None:
        parts.append(f"gates open {int(gates_open)}")
    if boundary:
        parts.append("EVENT")
    draw.text((6, 3), "   ".join(parts), fill=(255, 255, 255), font=font)
    small = ImageFont.load_default(size=11)
    draw.text((6, 22), "RGB view", fill=(200, 200, 200), font=small)
    draw.text((PANEL + 6, 22), "DSA4-depth channels 0-3", fill=(200, 200, 200), font=small)
    half = PANEL // 2
    for i, name in enumerate(DSA4_NAMES):
        x, y = PANEL + (i % 2) * half + 4, BANNER + (i // 2) * half + 2
        draw.text((x, y), f"{i}: {name}", fill=(255, 220, 0), font=small)
    return np.asarray(image)


def _views(env) -> tuple[np.ndarray, np.ndarray]:
    """The (unwrapped) PegTransfer env's 256 x 256 RGB view and its DSA4 channels."""
    base = env.unwrapped
    return base.camera.render(size=PANEL)[0], base.dsa4()


def record_episode(
    env,
    act: Callable[[np.ndarray, bool], tuple[int, dict[str, Any]]],
    seed: int,
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Roll out one episode with `act(obs, is_first) -> (action, extras)`; returns frames.

    extras may hold `code` (manager code), `boundary` (manager update accepted) and `gate`
    ([d] binary context gates), as the hierarchical agent's policy extras do.
    """
    obs, info = env.reset(seed=seed)
    frames, is_first, step, ret = [], True, 0, 0.0
    while True:
        action, extras = act(obs, is_first)
        rgb, dsa4 = _views(env)
        gate = extras.get("gate")
        frames.append(
            compose_frame(
                rgb,
                dsa4,
                step,
                phase=info.get("phase"),
                code=extras.get("code"),
                gates_open=None if gate is None else int(np.asarray(gate).sum()),
                boundary=bool(extras.get("boundary", False)),
            )
        )
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        is_first, step = False, step + 1
        if terminated or truncated:
            rgb, dsa4 = _views(env)
            frames.append(compose_frame(rgb, dsa4, step, phase=info.get("phase")))
            return frames, {
                "steps": step,
                "return": ret,
                "success": bool(info.get("is_success", False)),
            }


def oracle_actor(env) -> Callable[[np.ndarray, bool], tuple[int, dict[str, Any]]]:
    from s2hwm.envs.oracle import Oracle

    oracle = Oracle(env)

    def act(_obs, is_first):
        if is_first:
            oracle.reset()
        return oracle.act(), {}

    return act


def agent_actor(agent) -> Callable[[np.ndarray, bool], tuple[Any, dict[str, Any]]]:
    """Deterministic policy of a trained agent, one env (batch of 1)."""
    import torch

    state = {"s": agent.initial_state(1)}

    def act(obs, is_first):
        with torch.no_grad():
            action, state["s"], extras = agent.policy(
                np.asarray(obs)[None], np.array([is_first]), state["s"], mode="eval"
            )
        return np.asarray(action)[0], {k: np.asarray(v)[0] for k, v in (extras or {}).items()}

    return act


def load_run_agent(run_dir: str | Path, checkpoint: str | Path | None = None):
    """(config, agent) from a PegTransfer run directory's latest (or the given) checkpoint."""
    from s2hwm.training.eval_run import load_agent

    cfg, agent, _, _ = load_agent(run_dir, checkpoint)
    if cfg.env.name != "peg_transfer":
        raise ValueError(f"demo needs a PegTransfer run; {run_dir} trained on {cfg.env.name!r}")
    return cfg, agent
