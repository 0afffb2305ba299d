"""A short GIF of a test lap, so a reader sees the behaviour the numbers describe.

The policy is any `Callable[[obs], int]`; the report takes the greedy policy of a rule-based
DQN run from `lcbench.agents.load_greedy_policy` and falls back to a fixed keep-lane policy,
saying so on the page, when there is none. The frames are written by the environment's own
`lcbench.env.video.record_episode` (highway-env `rgb_array` rendering, headless).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mlflow.tracking import MlflowClient

log = logging.getLogger(__name__)

Policy = Callable[[object], int]


@dataclass
class LapClip:
    path: Path
    description: str


def keep_lane_policy(obs) -> int:
    """The fallback: action 0 (stay in lane) everywhere; only used when no trained run exists."""
    return 0


def _clip_runs(cfg, data) -> tuple[dict | None, dict | None]:
    """(test run, train run) of the clip's method, lowest seed, preferring the paper sweep."""
    for experiment in (cfg.paper_experiment, None):
        tests = data.select("test", experiment=experiment, method=cfg.gif.method)
        trains = data.select("train", experiment=experiment, method=cfg.gif.method)
        if trains.empty:
            continue
        trains = trains.sort_values("seed")
        linked = tests[tests["train_run_id"].isin(list(trains["run_id"]))].sort_values("seed")
        if not linked.empty:
            test = linked.iloc[0].to_dict()
            train = trains[trains["run_id"] == test["train_run_id"]].iloc[0].to_dict()
            return test, train
        return None, trains.iloc[0].to_dict()
    return None, None


def _run_config(tracking_uri: str, run_id: str) -> dict:
    """The resolved config the run logged as its `config.yaml` artifact."""
    import tempfile

    import yaml

    from lcbench import tracking

    client = MlflowClient(tracking_uri=tracking_uri)
    with tempfile.TemporaryDirectory() as tmp:
        local = tracking.retry(client.download_artifacts, run_id, "config.yaml", tmp)
        return yaml.safe_load(Path(local).read_text())


def _default_env_config(rules_on: bool) -> dict:
    from lcbench.env import LaneChangeEnv

    rules = dict(LaneChangeEnv.default_config().get("rules", {}))
    rules["enabled"] = bool(rules_on)
    return {"rules": rules}


def _clip_seconds(path: Path, env_cfg: dict, fps: int) -> float:
    """Simulated seconds the GIF covers (a short smoke lap may end before cfg.gif.seconds)."""
    import imageio.v3 as iio

    from lcbench.env import LaneChangeEnv

    sim_hz = env_cfg.get(
        "simulation_frequency", LaneChangeEnv.default_config()["simulation_frequency"]
    )
    every = max(1, round(sim_hz / fps))
    n_frames = iio.improps(path, index=None).shape[0]
    return n_frames * every / sim_hz


def render_clip(cfg, data, path: Path) -> LapClip:
    """Record cfg.gif.seconds of a test lap of cfg.gif.method, or of the fallback policy.

    With a trained run, the clip replays the first test episode of its test run: the test
    run's env config and episode seed, the train run's greedy Q-network.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from lcbench.env.video import record_episode

    test, train = _clip_runs(cfg, data)
    rules_on = cfg.gif.method != "dqn"
    policy, reason, env_cfg, seed = None, "", None, cfg.gif.seed
    if train is None:
        reason = f"no FINISHED '{cfg.gif.method}' training run in MLflow"
    else:
        try:
            from lcbench.agents import load_greedy_policy

            policy = load_greedy_policy(train["run_id"], data.tracking_uri)
            from lcbench.agents.envs import episode_seed
            from lcbench.config import env_kwargs

            source = test if test is not None else train
            run_cfg = _run_config(data.tracking_uri, source["run_id"])
            env_cfg = env_kwargs(run_cfg["env"])
            seed = episode_seed(int(run_cfg["seed"]), "test", 0)
        except Exception as exc:
            reason = f"the policy of run {train['run_id']} could not be loaded ({exc})"
            log.warning("falling back to keep-lane for the clip: %s", reason)
            policy = None
    if policy is None or env_cfg is None:
        policy, env_cfg = None, _default_env_config(rules_on)
    log.info("recording %.0f s of a test lap to %s", cfg.gif.seconds, path)
    record_episode(
        policy or keep_lane_policy,
        path,
        config=env_cfg,
        seed=seed,
        max_seconds=cfg.gif.seconds,
        fps=cfg.gif.fps,
    )
    shown_s = _clip_seconds(path, env_cfg, cfg.gif.fps)
    filt = "on" if env_cfg.get("rules", {}).get("enabled", rules_on) else "off"
    if policy is not None:
        of_test = f"test run {test['run_id']}, " if test is not None else ""
        desc = (
            f"Greedy policy of {cfg.gif.method} training run {train['run_id']} "
            f"(seed {train['seed']}; {of_test}rule filter {filt}): the first "
            f"{shown_s:.0f} s of its first test episode (episode seed {seed})."
        )
    else:
        desc = (
            f"FALLBACK: {reason}. This clip shows the keep-lane policy (always action 0) "
            f"with the rule filter {filt} and the default environment, not a learned policy: "
            f"the first {shown_s:.0f} s of a lap (episode seed {seed})."
        )
    return LapClip(Path(path), desc)
