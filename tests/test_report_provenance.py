"""The report's page says which package versions its runs recorded, and names its store
without the absolute path of the machine it ran on."""

from __future__ import annotations

from importlib import metadata

from lcbench import tracking
from lcbench.config import Config
from lcbench.report.build import GifConfig, ReportConfig, build_report
from lcbench.report.data import load_runs, package_versions
from lcbench.semantics import cpu_kind
from lcbench.tracking.store import PROJECT_DIR, describe_store


def test_the_store_is_named_without_this_machines_paths(tmp_path):
    assert describe_store(f"sqlite:///{PROJECT_DIR / 'mlflow.db'}") == (
        "sqlite:///mlflow.db (project store)"
    )
    inside = f"sqlite:///{PROJECT_DIR / 'outputs' / 'smoke' / 'mlflow.db'}"
    assert describe_store(inside) == "sqlite:///outputs/smoke/mlflow.db (in the project)"
    outside = describe_store(f"sqlite:///{tmp_path / 'runs.db'}?mode=ro")
    assert outside == "an SQLite file runs.db outside the project"
    assert describe_store("http://alice:secret@mlflow.example.org:5000") == (
        "http://mlflow.example.org:5000"
    )
    assert describe_store("http://127.0.0.1:5000") == "http://127.0.0.1:5000"


def _test_run(client, exp_id, seed: int) -> str:
    cfg = Config()
    cfg.method.name = "keep_lane"
    cfg.seed = seed
    cfg.experiment_name = "paper_table"
    labels = tracking.run_labels(cfg)
    run = tracking.start_run(client, exp_id, f"s{seed}", tracking.run_tags(cfg, labels, "test"))
    run.finish()
    return run.run_id


def test_the_page_shows_the_versions_the_runs_recorded(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "lcbench", uri)
    _test_run(client, exp_id, 0)
    _test_run(client, exp_id, 1)
    older = _test_run(client, exp_id, 2)
    client.set_tag(older, "lcbench.version.torch", "2.12.0")  # one run made with another torch

    rows = package_versions(load_runs(uri, progress=False).runs)
    torch = metadata.version("torch")
    assert rows[:3] == [["lcbench", metadata.version("lcbench"), "3"], ["torch", torch, "2"]] + [
        ["torch", "2.12.0", "1"]
    ]
    assert ["mlflow", metadata.version("mlflow"), "3"] in rows
    assert rows[-1] == ["CPU", cpu_kind(), "3"]
    client.set_tag(older, "lcbench.cpu", "GenuineIntel AVX512")
    client.delete_tag(_test_run(client, exp_id, 3), "lcbench.cpu")  # from before the tag
    rows = package_versions(load_runs(uri, progress=False).runs)
    assert rows[-3:] == [
        ["CPU", cpu_kind(), "2"],
        ["CPU", "GenuineIntel AVX512", "1"],
        ["CPU", "not recorded", "1"],
    ]

    cfg = ReportConfig(
        tracking_uri=uri,
        out_dir=str(tmp_path / "report"),
        progress=False,
        log_to_mlflow=False,
        gif=GifConfig(enabled=False),
    )
    page = (build_report(cfg).out_dir / "index.html").read_text()
    assert "Package versions" in page
    assert f'<td class="text">torch</td><td class="text">{torch}</td><td>3</td>' in page
    assert f'<td class="text">CPU</td><td class="text">{cpu_kind()}</td><td>2</td>' in page
    assert "from MLflow at an SQLite file mlflow.db outside the project" in page
    assert str(tmp_path) not in page
