"""Bad input at every entry point: exit status 2 and one line on stderr that names the key,
before anything is simulated or written (the README's promise)."""

from __future__ import annotations

import pytest

CASES = [
    ("pipelines.train", ["method=nope"], "method"),
    ("pipelines.train", ["agent.lr=-1"], "agent.lr"),
    ("pipelines.train", ["train.episodes=0"], "train.episodes"),
    ("pipelines.train", ["env.traffic_core=warp"], "traffic_core"),
    ("pipelines.train", ["agent.gamma=1.5"], "agent.gamma"),
    ("pipelines.evaluate", ["test.episodes=0"], "test.episodes"),
    ("pipelines.evaluate", ["reward=nope"], "reward"),
    ("pipelines.report", ["foo=1"], "foo"),
    ("pipelines.report", ["bootstrap.confidence=2"], "bootstrap.confidence"),
    ("pipelines.report", ["bootstrap.n_resamples=0"], "bootstrap.n_resamples"),
    ("pipelines.reproduce", ["experiments=[nope]"], "experiments"),
    ("pipelines.reproduce", ["jobs=0"], "jobs"),
    ("pipelines.reproduce", ["launcher=warp"], "launcher"),
    ("pipelines.bench", ["train_decisions=abc"], "train_decisions"),
    ("pipelines.bench", ["foo=1"], "foo"),
    ("pipelines.bench", ["pool_pairs=[[3]]"], "pool_pairs"),
    ("pipelines.bench", ["kernel_agents=[0,5]"], "kernel_agents"),
    ("pipelines.register", ["model_name=x"], "run_id"),
    ("pipelines.register", ["run_id=abc"], "run_id"),
    ("pipelines.register", [f"run_id={'0' * 32}", "model_name=a/b"], "model_name"),
    ("pipelines.register", [f"run_id={'0' * 32}"], "no MLflow store"),
    ("pipelines.register", ["--cfg"], "--cfg"),
    ("pipelines.anatomy", ["foo=1"], "foo"),
    ("pipelines.anatomy", ["methods=[bogus]"], "methods"),
    ("pipelines.anatomy", ["experiments=[../x]"], "experiments"),
    ("pipelines.anatomy", [], "no MLflow store"),
]


@pytest.mark.parametrize(
    "module, args, key", CASES, ids=[f"{m}:{a[0] if a else ''}" for m, a, _ in CASES]
)
@pytest.mark.slow
def test_bad_input_is_one_line_naming_the_key_and_exit_2(run_pipeline, tmp_path, module, args, key):
    store = tmp_path / "mlflow.db"
    proc = run_pipeline(
        module, *args, env={"MLFLOW_TRACKING_URI": f"sqlite:///{store}"}, timeout=120
    )
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1, proc.stderr
    assert key in lines[0] and "error" in lines[0]
    assert not store.exists()  # nothing was created in the store
