"""Write a short video (GIF or MP4) of one episode rendered by highway-env.

A GIF is written from palette frames built here: highway-env draws a lap in a handful of flat
colours, so every frame maps exactly onto one shared palette by a lookup table. imageio (through
Pillow) instead quantizes each RGB frame to its own adaptive palette, ~10 ms a frame and ~5 s of
a 30 s test lap's ~7 s; the pictures are the same (tests/test_env.py). A lap with more colours
than a palette holds is left to imageio.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image

from lcbench.env.lane_change_env import LaneChangeEnv

Policy = Callable[[dict], int]


def record_episode(
    make_policy: Callable[[LaneChangeEnv], Policy],
    path: str | Path,
    config: dict | None = None,
    seed: int = 0,
    max_seconds: float = 30.0,
    fps: int = 15,
) -> Path:
    """Drive `make_policy(env)` for up to `max_seconds` of simulated time and save the frames
    to `path` (the baselines read the env they drive; a learned policy ignores it).

    Frames are taken every simulation step at `fps` frames per simulated second, so the video
    plays in real time; the format follows the suffix (.gif or .mp4).
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    env = LaneChangeEnv(config=config, render_mode="rgb_array")
    policy = make_policy(env)
    frames: list[np.ndarray] = []
    every = max(1, round(env.params.simulation_frequency / fps))
    counter = {"steps": 0}

    def capture() -> None:
        counter["steps"] += 1
        if counter["steps"] % every == 0:
            frames.append(env.render())

    obs, _ = env.reset(seed=seed)
    env.frame_callback = capture
    done = False
    while not done and env.time < max_seconds:
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        done = terminated or truncated
    env.close()
    if path.suffix.lower() == ".gif":
        save_gif(frames, path, fps)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return path


def save_gif(frames: list[np.ndarray], path: str | Path, fps: int) -> None:
    """RGB frames (H, W, 3, uint8) as a looping GIF at `fps`."""
    images = palette_frames(frames)
    if images is None:
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
        return
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 / fps, loop=0)


UNSEEN = 255  # a colour not in the palette yet; so a palette holds at most 255 colours


def palette_frames(frames: list[np.ndarray]) -> list[Image.Image] | None:
    """The frames as palette images sharing one palette of every colour they use, exactly;
    None if they use more colours than a GIF palette holds."""
    index = np.full(1 << 24, UNSEEN, dtype=np.uint8)  # 24-bit colour -> palette index
    colours: list[int] = []
    indexed = []
    for frame in frames:
        rgb = frame.astype(np.uint32)
        packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
        pixels = index[packed]
        unseen = pixels == UNSEEN
        if unseen.any():
            for colour in np.unique(packed[unseen]).tolist():
                if len(colours) == UNSEEN:
                    return None
                index[colour] = len(colours)
                colours.append(colour)
            pixels = index[packed]
        indexed.append(pixels)
    palette = [part for c in colours for part in (c >> 16, (c >> 8) & 255, c & 255)]
    images = []
    for pixels in indexed:
        image = Image.fromarray(pixels, mode="P")
        image.putpalette(palette)
        images.append(image)
    return images
