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

log = logging.getLogger(__name__)

Policy = Callable[[object], int]


@dataclass
class LapClip:
    path: Path
    description: str


def keep_lane_policy(obs) -> int:
    """The fallback: action 0 (stay in lane) everywhere; only used when no trained run exists."""
    return 0


def _policy_run(cfg, data):
    """The lowest-seed FINISHED training run of the clip's method, preferring the paper sweep."""
    for experiment in (cfg.paper_experiment, None):
        runs = data.select("train", experiment=experiment, method=cfg.gif.method)
        if not runs.empty:
            return runs.sort_values("seed").iloc[0].to_dict()
    return None


def run_env_config(tracking_uri: str, run_id: str | None, rules_on: bool) -> dict:
    """The env config a run used (its `env.*` params the env knows), with its rule filter."""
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
    """Record cfg.gif.seconds of a test lap of cfg.gif.method, or of the fallback policy."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from lcbench.env.video import record_episode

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
    env_cfg = run_env_config(data.tracking_uri, None if run is None else run["run_id"], rules_on)
    log.info("recording %.0f s of a test lap to %s", cfg.gif.seconds, path)
    record_episode(
        policy or keep_lane_policy,
        path,
        config=env_cfg,
        seed=cfg.gif.seed,
        max_seconds=cfg.gif.seconds,
        fps=cfg.gif.fps,
    )
    filt = "on" if rules_on else "off"
    if policy is not None:
        desc = (
            f"Greedy policy of {cfg.gif.method} training run {run['run_id']} "
            f"(seed {run['seed']}), rule filter {filt}: the first {cfg.gif.seconds:g} s of "
            f"a test lap (episode seed {cfg.gif.seed}), played in simulated time."
        )
    else:
        desc = (
            f"FALLBACK: {reason}. This clip shows the keep-lane policy (always action 0) "
            f"with the rule filter {filt}, not a learned policy: the first "
            f"{cfg.gif.seconds:g} s of a lap (episode seed {cfg.gif.seed})."
        )
    return LapClip(Path(path), desc)
