"""A short GIF of a test lap, so a reader sees the behaviour the numbers describe.

The policy is any `Callable[[obs], int]`; the report gets the greedy policy of a rule-based
DQN run from `lcbench.agents.load_greedy_policy` and falls back to a fixed policy (saying so)
when there is none. Frames come from highway-env's `rgb_array` rendering, headless.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

log = logging.getLogger(__name__)

Policy = Callable[[object], int]


@dataclass
class LapClip:
    path: Path | None
    seconds: float
    frames: int
    description: str


def keep_lane_policy(obs) -> int:
    """The fallback: action 0 (stay in lane) everywhere; only used when no trained run exists."""
    return 0


def _downscale(frame: np.ndarray, max_width: int) -> np.ndarray:
    h, w = frame.shape[:2]
    if w <= max_width:
        return frame
    step = int(np.ceil(w / max_width))
    return frame[::step, ::step]


def collect_frames(
    env, policy: Policy, *, seconds: float = 30.0, seed: int = 0, progress: bool = True
) -> tuple[list[np.ndarray], list[float]]:
    """Step the env with the policy until `seconds` of simulated time; a frame per decision.

    Returns frames and the simulated time each one lasts, so the GIF plays in real time even
    though decision periods differ in length.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    obs, info = env.reset(seed=seed)
    frames, durations = [env.render()], []
    t_prev = float(info.get("time_s", 0.0))
    bar = tqdm(total=round(seconds), desc="rendering test lap (s)", disable=not progress)
    while True:
        obs, _, terminated, truncated, info = env.step(int(policy(obs)))
        t = float(info.get("time_s", t_prev + 1.0))
        durations.append(max(t - t_prev, 0.05))
        bar.update(min(round(t) - round(t_prev), max(0, round(seconds) - bar.n)))
        t_prev = t
        frames.append(env.render())
        if terminated or truncated or t >= seconds:
            break
    durations.append(durations[-1] if durations else 1.0)
    bar.close()
    return frames, durations


def write_gif(
    frames: list[np.ndarray], durations_s: list[float], path: Path, max_width: int = 720
) -> Path:
    """GIF with per-frame durations (ms), looping forever."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    small = [_downscale(np.asarray(f, dtype=np.uint8), max_width) for f in frames]
    iio.imwrite(
        path,
        np.stack(small),
        extension=".gif",
        duration=[int(round(d * 1000)) for d in durations_s],
        loop=0,
    )
    return path


def _policy_run(cfg, data):
    """The lowest-seed FINISHED training run of the clip's method, preferring the paper sweep."""
    for experiment in (cfg.paper_experiment, None):
        runs = data.select("train", experiment=experiment, method=cfg.gif.method)
        if not runs.empty:
            return runs.sort_values("seed").iloc[0]
    return None


def _run_env_config(tracking_uri: str, run_id: str | None, rules_on: bool) -> dict:
    """The env config of the run (its `env.*` params that the env knows), rule filter as used."""
    from lcbench.env import LaneChangeEnv

    defaults = LaneChangeEnv.default_config()
    config: dict = {}
    if run_id is not None:
        import yaml
        from mlflow.tracking import MlflowClient

        params = MlflowClient(tracking_uri=tracking_uri).get_run(run_id).data.params
        for key, value in params.items():
            name = key.split(".", 1)[1] if key.startswith("env.") else None
            if name in defaults and not isinstance(defaults[name], dict):
                try:
                    config[name] = yaml.safe_load(value)
                except yaml.YAMLError:
                    continue
    rules = dict(defaults.get("rules", {}))
    rules["enabled"] = bool(rules_on)
    config["rules"] = rules
    return config


def render_clip(cfg, data, path: Path) -> LapClip:
    """Render cfg.gif.seconds of a test lap of cfg.gif.method, or of the fallback policy."""
    from lcbench.env import LaneChangeEnv

    run = _policy_run(cfg, data)
    policy, reason = None, ""
    if run is None:
        reason = f"no FINISHED '{cfg.gif.method}' training run in MLflow"
    else:
        try:
            from lcbench.agents import load_greedy_policy

            policy = load_greedy_policy(run["run_id"], data.tracking_uri)
        except Exception as exc:
            reason = f"the policy of run {run['run_id']} could not be loaded ({exc})"
            log.warning("falling back to keep-lane for the clip: %s", reason)
    rules_on = cfg.gif.method != "dqn"
    env_cfg = _run_env_config(data.tracking_uri, None if run is None else run["run_id"], rules_on)
    env = LaneChangeEnv(config=env_cfg, render_mode="rgb_array")
    try:
        frames, durations = collect_frames(
            env, policy or keep_lane_policy, seconds=cfg.gif.seconds, seed=cfg.gif.seed,
            progress=cfg.progress)
    finally:
        env.close()
    write_gif(frames, durations, path, max_width=cfg.gif.max_width)
    sim_s = float(sum(durations[:-1]))
    if policy is not None:
        desc = (f"Greedy policy of {cfg.gif.method} training run {run['run_id']} "
                f"(seed {run['seed']}), rule filter {'on' if rules_on else 'off'}, "
                f"first {sim_s:.0f} s of a test lap (episode seed {cfg.gif.seed}), "
                "one frame per decision, played in simulated time.")
    else:
        desc = (f"FALLBACK: {reason}. This clip shows the keep-lane policy (always action 0) "
                f"with the rule filter {'on' if rules_on else 'off'}, not a learned policy: "
                f"first {sim_s:.0f} s of a lap (episode seed {cfg.gif.seed}).")
    return LapClip(Path(path), sim_s, len(frames), desc)
