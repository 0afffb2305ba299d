"""Security: servers bind 127.0.0.1, checkpoints load weights only, and nothing from a config
or an artifact runs as code."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import torch
from conftest import REPO

from lcbench import tracking

SOURCES = sorted([*(REPO / "lcbench").rglob("*.py"), *(REPO / "pipelines").rglob("*.py")])
# Calls that run code named by data: builtins, unpicklers, unsafe YAML, Hydra's instantiate.
FORBIDDEN_NAMES = {"eval", "exec", "compile", "__import__", "instantiate"}
FORBIDDEN_ATTRS = {
    ("pickle", "load"),
    ("pickle", "loads"),
    ("pickle", "Unpickler"),
    ("marshal", "loads"),
    ("yaml", "load"),
    ("yaml", "unsafe_load"),
    ("yaml", "full_load"),
    ("utils", "instantiate"),
    ("importlib", "import_module"),
}


def _calls(tree: ast.AST):
    """(enclosing function's qualified name, call) for every call in the module."""

    def walk(node: ast.AST, scope: str):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                yield from walk(child, f"{scope}.{child.name}" if scope else child.name)
                continue
            if isinstance(child, ast.Call):
                yield scope, child
            yield from walk(child, scope)

    yield from walk(tree, "")


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name and isinstance(kw.value, ast.Constant):
            return kw.value.value
    return None


def _scan(source: str, name: str) -> tuple[list[str], list[str]]:
    """The offences in one module's source, and where it calls torch.load (function names)."""
    offences, torch_loads = [], []
    for scope, call in _calls(ast.parse(source, name)):
        where = f"{name}:{call.lineno}"
        fn = call.func
        if isinstance(fn, ast.Name) and fn.id in FORBIDDEN_NAMES:
            offences.append(f"{where} {fn.id}()")
        elif isinstance(fn, ast.Attribute):
            owner = fn.value.id if isinstance(fn.value, ast.Name) else None
            if (owner, fn.attr) in FORBIDDEN_ATTRS:
                offences.append(f"{where} {owner}.{fn.attr}()")
            if (owner, fn.attr) == ("torch", "load"):
                torch_loads.append(f"{name}:{scope}")
                if _keyword(call, "weights_only") is not True:
                    offences.append(f"{where} torch.load without weights_only=True")
            if fn.attr == "load" and _keyword(call, "allow_pickle") is True:
                offences.append(f"{where} load(allow_pickle=True)")
    return offences, torch_loads


def test_the_scan_finds_each_kind_of_offence():
    """The scanner itself, on a module that does every forbidden thing once."""
    bad = """
import pickle, yaml, marshal, importlib, torch, numpy as np
from hydra.utils import instantiate
eval("1"); exec("x = 1"); compile("1", "f", "eval"); __import__("os")
pickle.load(f); pickle.loads(b); pickle.Unpickler(f); marshal.loads(b)
yaml.load(s); yaml.unsafe_load(s); yaml.full_load(s); importlib.import_module("os")
instantiate(cfg)
def restore(path):
    torch.load(path)
    torch.load(path, weights_only=False)
    torch.load(path, weights_only=True)
    np.load(path, allow_pickle=True)
yaml.safe_load(s); np.load(path)
"""
    offences, torch_loads = _scan(bad, "bad.py")
    found = [o.split(" ", 1)[1] for o in offences]
    assert found == [
        "eval()",
        "exec()",
        "compile()",
        "__import__()",
        "pickle.load()",
        "pickle.loads()",
        "pickle.Unpickler()",
        "marshal.loads()",
        "yaml.load()",
        "yaml.unsafe_load()",
        "yaml.full_load()",
        "importlib.import_module()",
        "instantiate()",
        "torch.load without weights_only=True",
        "torch.load without weights_only=True",
        "load(allow_pickle=True)",
    ]
    assert torch_loads == ["bad.py:restore"] * 3


def test_no_code_from_data_and_every_torch_load_is_weights_only():
    assert REPO / "lcbench" / "tracking" / "__init__.py" in SOURCES
    assert REPO / "pipelines" / "train.py" in SOURCES
    offences, torch_loads = [], []
    for path in SOURCES:
        found, loads = _scan(path.read_text(), str(path.relative_to(REPO)))
        offences += found
        torch_loads += loads
    assert not offences, offences
    # torch.load is called exactly where checkpoints and the Q-network (the run's artifact, or
    # its MLflow Model's data) are read back
    assert sorted(torch_loads) == [
        "lcbench/tracking/run.py:Run.load_checkpoint",
        "lcbench/tracking/run.py:read_q_network",
    ]


class _Payload:
    """Unpickled without weights_only, this opens (creates) the marker file: code from data."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_artifact_that_would_run_code_is_refused(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "security", uri)
    run = tracking.start_run(client, exp_id, "evil", {})
    run.save_checkpoint({"episode": 2, "w": torch.arange(3)})  # slot 0, a real checkpoint
    marker = tmp_path / "pwned"
    evil = tmp_path / "upload"
    evil.mkdir()
    for name in ("slot1.pt", "q_network.pt"):
        torch.save({"episode": 4, "w": _Payload(marker)}, evil / name)
    client.log_artifact(run.run_id, str(evil / "slot1.pt"), "checkpoints")  # the "newer" slot
    client.log_artifact(run.run_id, str(evil / "q_network.pt"), "model")

    state = tracking.resume_run(client, run.run_id).load_checkpoint()
    assert state["episode"] == 2  # the weights-only slot, not the payload
    with pytest.raises(tracking.TrackingError, match="does not load as weights only"):
        tracking.load_q_network(client, run.run_id)
    assert not marker.exists()
    torch.load(evil / "slot1.pt", weights_only=False)  # the payload is live: this runs it
    assert marker.exists()


def _recipe(makefile: str, target: str) -> str:
    match = re.search(rf"^{target}:.*\n((?:\t.*\n)+)", makefile, re.M)
    assert match, target
    return match.group(1)


def test_servers_bind_localhost():
    makefile = (REPO / "Makefile").read_text()
    for target in ("ui", "server", "serve-policy"):
        recipe = _recipe(makefile, target)
        assert "mlflow" in recipe and "--host 127.0.0.1" in recipe, target
    assert "0.0.0.0" not in makefile
