"""The wheel stands alone: installed (not editable) into a fresh venv, its console scripts find
their configs (conf/ ships inside as pipelines/conf) and compose a run, from any directory."""

from __future__ import annotations

import os
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest
from conftest import REPO


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_wheel_installed_in_a_fresh_venv_runs_its_console_scripts(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(wheels)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("lcbench-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    # The dependencies come from this venv's site-packages, as plain paths: its .pth files (the
    # editable install of lcbench among them) are not run, so lcbench can only come from the wheel.
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(purelib, "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    located = subprocess.run(
        [
            str(python),
            "-c",
            "import lcbench, pipelines._common as c; print(lcbench.__file__, c.CONF_DIR)",
        ],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert located.returncode == 0, located.stderr[-2000:]
    package_file, conf_dir = located.stdout.split()
    assert package_file.startswith(purelib) and conf_dir.startswith(purelib)
    job = subprocess.run(
        [str(env_dir / "bin" / "lcbench-train"), "--cfg", "job", "method=rule_dqn", "env=smoke"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert job.returncode == 0, job.stderr[-2000:]
    assert "name: rule_dqn" in job.stdout and "lap_length_m: 300.0" in job.stdout
    assert "enabled: true" in job.stdout  # the method's rule filter, from the packaged conf
    sweep = subprocess.run(  # lcbench's sweeper is a Hydra plugin the wheel installs
        [str(env_dir / "bin" / "lcbench-train"), "experiment=paper_table", "--cfg", "hydra"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    assert "lcbench_sweeper.grouped_sweeper.GroupedSweeper" in sweep.stdout
    bad = subprocess.run(
        [str(env_dir / "bin" / "lcbench-train"), "agent.lr=-1"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "agent.lr=-1.0" in bad.stderr
    assert not (elsewhere / "mlflow.db").exists()
