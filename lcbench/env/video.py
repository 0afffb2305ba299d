"""Write a short video (GIF or MP4) of one episode rendered by highway-env."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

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
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return path
