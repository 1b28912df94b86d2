"""Untrusted inputs: nothing a user hands StemVLA (checkpoint, dataset, config, override) is unpickled
or executed. The package and bench/ are scanned by their syntax trees, so a comment or a docstring
that names ``torch.load`` does not count, and a call split over lines does."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import stemvla
from stemvla.configs.train import ConfigError, train_config
from stemvla.recipes import online_finetune

ROOT = Path(stemvla.__file__).resolve().parent.parent
SOURCES = sorted([*(ROOT / "stemvla").rglob("*.py"), *(ROOT / "bench").rglob("*.py")])


def _calls(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node


def _name(func: ast.expr) -> str:
    """``torch.load`` for ``torch.load(...)``, ``eval`` for ``eval(...)``, "" for anything else."""
    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    if isinstance(func, ast.Name):
        parts.append(func.id)
        return ".".join(reversed(parts))
    return ""


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name and isinstance(kw.value, ast.Constant):
            return kw.value.value
    return None


def _where(path: Path, node: ast.AST) -> str:
    return f"{path.relative_to(ROOT)}:{node.lineno}"


def test_the_scan_sees_the_package() -> None:
    assert len(SOURCES) > 40 and ROOT / "stemvla" / "training" / "checkpoint.py" in SOURCES


def test_every_torch_load_is_weights_only() -> None:
    found, bad = 0, []
    for path in SOURCES:
        for call in _calls(path):
            if _name(call.func) == "torch.load":
                found += 1
                if _keyword(call, "weights_only") is not True:
                    bad.append(_where(path, call))
    assert found >= 3  # optimizer.pt, rl_state.pt, VGGT weights
    assert not bad, f"torch.load without weights_only=True: {bad}"


def test_numpy_load_refuses_pickles() -> None:
    bad = [
        _where(path, call)
        for path in SOURCES
        for call in _calls(path)
        if _name(call.func) in ("np.load", "numpy.load") and _keyword(call, "allow_pickle") is not False
    ]
    assert not bad, f"np.load without allow_pickle=False: {bad}"


def test_no_pickle_eval_or_exec() -> None:
    banned_calls = {"eval", "exec", "compile", "pickle.load", "pickle.loads", "torch.jit.load"}
    bad = [
        _where(path, call) for path in SOURCES for call in _calls(path) if _name(call.func) in banned_calls
    ]
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                if any(n.split(".")[0] in ("pickle", "dill", "cloudpickle", "marshal") for n in names):
                    bad.append(_where(path, node))
    assert not bad, f"pickle / eval / exec: {bad}"


def test_override_values_are_parsed_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    payload = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    with pytest.raises(ConfigError, match="seed: expected an int"):
        train_config("quick", seed=payload)
    assert train_config("quick", run_name=payload).run_name == payload  # a str field keeps the text
    with pytest.raises(ConfigError, match="model.hidden_size: expected an int"):
        train_config("quick", **{"model.hidden_size": payload})
    with pytest.raises(ConfigError, match="model.overrides.chunk_size: expected an int"):
        online_finetune.parse_args(["quick", f"model.overrides.chunk_size={payload}"])
    assert online_finetune.parse_args(["quick", f"run.run_name={payload}"]).run.run_name == payload
    assert not marker.exists()
