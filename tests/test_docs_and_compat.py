"""The project's own docs name every config key, and the private-API shim refuses versions it
was not written for."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from lcbench import compat
from lcbench.config import Config

REPO = Path(__file__).resolve().parents[1]


def _keys(cls, prefix=""):
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.type) or (
            isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory)
        ):
            yield from _keys(f.default_factory, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


def test_contracts_list_every_config_key():
    text = (REPO / "docs" / "contracts.md").read_text()
    missing = []
    for key in _keys(Config):
        env_key = key.removeprefix("env.")
        if (
            f"`{key}`" not in text
            and f"`{env_key}`" not in text
            and f".{key.rsplit('.', 1)[-1]}`" not in text
        ):
            missing.append(key)
    assert not missing, f"docs/contracts.md does not list {missing}"


def test_docs_stand_alone():
    for path in [REPO / "README.md", *(REPO / "docs").glob("*.md")]:
        text = path.read_text()
        assert "../shared" not in text and "PAPER.md" not in text, path


@pytest.mark.parametrize("package", sorted(compat.PINNED))
def test_a_version_outside_the_pinned_range_is_one_line_naming_it(monkeypatch, package):
    real = compat.metadata.version
    monkeypatch.setattr(
        compat.metadata, "version", lambda name: "0.0.1" if name == package else real(name)
    )
    with pytest.raises(ImportError) as error:
        compat.check_versions()
    message = str(error.value)
    assert package in message and "0.0.1" in message and "\n" not in message
    monkeypatch.setattr(compat.metadata, "version", real)
    compat.check_versions()  # the installed versions pass
