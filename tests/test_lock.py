"""requirements.lock: what `make setup` installs, exactly and with hashes, within the ranges of
pyproject.toml, for torch's CPU build (a range admitting another build pulls GBs of CUDA)."""

from __future__ import annotations

import re

import tomllib
from conftest import REPO
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

LOCK = REPO / "requirements.lock"


def _pins() -> dict[str, tuple[Version, list[str]]]:
    """name -> (pinned version, its hashes), from the lock's `name==version \\ --hash=...`."""
    pins, name = {}, None
    for line in LOCK.read_text().splitlines():
        pin = re.match(r"^([A-Za-z0-9._-]+)==(\S+)", line)
        if pin:
            name = canonicalize_name(pin.group(1))
            pins[name] = (Version(pin.group(2)), [])
        elif name and (digest := re.search(r"--hash=sha256:([0-9a-f]{64})", line)):
            pins[name][1].append(digest.group(1))
    return pins


def _project() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_every_requirement_and_extra_is_pinned_within_its_range_with_hashes():
    project = _project()["project"]
    wanted = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():  # make setup installs every extra
        wanted += extra
    pins = _pins()
    assert len(pins) > len(wanted)  # and what they depend on
    for text in wanted:
        requirement = Requirement(text)
        name = canonicalize_name(requirement.name)
        assert name in pins, f"{text} is not in requirements.lock: run make lock"
        version, _ = pins[name]
        assert requirement.specifier.contains(version, prereleases=True), (text, str(version))
    for name, (version, hashes) in pins.items():
        assert hashes, f"{name}=={version} has no hash"
    assert "-e " not in LOCK.read_text() and "lcbench==" not in LOCK.read_text()


def test_the_lock_is_the_cpu_build_of_the_torch_setup_installs_first():
    makefile = (REPO / "Makefile").read_text()
    torch = re.search(r"^TORCH := torch==(\S+)$", makefile, re.M).group(1)
    version, hashes = _pins()["torch"]
    assert version.public == torch and version.local == "cpu" and len(hashes) == 1
    assert not [n for n in _pins() if n.startswith(("nvidia-", "cuda-", "triton"))]
    setup = makefile[makefile.index("$(BIN)/lcbench-train:") :].split("\n\n", 1)[0]
    steps = [line.strip() for line in setup.splitlines()[1:]]
    assert '$(PY) -m pip install --quiet "$(TORCH)"' in steps[2]
    assert "--require-hashes -r $(LOCK)" in steps[3]
    assert "--no-deps --no-build-isolation -e ." in steps[4]  # nothing unlocked, even to build


def test_the_build_backend_is_locked_too():
    setuptools = next(
        Requirement(r) for r in _project()["build-system"]["requires"] if "setuptools" in r
    )
    version, _ = _pins()["setuptools"]
    assert setuptools.specifier.contains(version)
