"""Every public name of ``instructmpc`` (its ``__all__``) and every public method and property of
the Rust binding classes carries a docstring at runtime, so ``help(im.LqMpc.rollout)`` tells a
user the arguments, shapes, units and errors; and ``_core.pyi`` carries those same docstrings
(the Rust ``///`` comments are their one source, ``scripts/sync_core_stub_docs.py`` copies them)."""

from __future__ import annotations

import importlib.util
import inspect
import types
from pathlib import Path

import pytest

import instructmpc as im
from instructmpc import _core

BINDING_CLASSES = [getattr(_core, name) for name in _core.__all__ if isinstance(getattr(_core, name), type)]


def _doc(obj: object) -> str:
    return (getattr(obj, "__doc__", None) or "").strip()


@pytest.mark.parametrize("name", im.__all__)
def test_public_name_is_documented(name: str) -> None:
    obj = getattr(im, name)
    if isinstance(obj, (str, int, float)):  # data such as __version__ carries no docstring
        return
    assert isinstance(obj, (type, types.FunctionType, types.BuiltinFunctionType)), (name, type(obj))
    # a class's __doc__ is its own (not inherited), so an undocumented class fails here
    assert _doc(obj), f"instructmpc.{name} has no docstring"


def test_binding_classes_are_found() -> None:
    names = {cls.__name__ for cls in BINDING_CLASSES}
    assert {"LqMpc", "RolloutResult", "BatteryMpc", "BatteryPlan", "BatteryScenarioPlan", "TheoryCore"} <= names


@pytest.mark.parametrize("cls", BINDING_CLASSES, ids=lambda c: c.__name__)
def test_binding_class_and_its_public_members_are_documented(cls: type) -> None:
    assert _doc(cls), f"{cls.__name__} has no docstring"
    missing = [name for name, member in vars(cls).items() if not name.startswith("_") and not _doc(member)]
    assert not missing, f"{cls.__name__}: undocumented {missing}"


def test_methods_document_arguments_shapes_and_errors_at_runtime() -> None:
    doc = _doc(im.LqMpc.rollout)
    for word in ("x0", "(T, n)", "(T, k, n)", "Returns", "Raises", "ShapeError"):
        assert word in doc, (word, doc)
    assert list(inspect.signature(im.LqMpc.rollout).parameters) == ["self", "x0", "w", "w_hat"]
    scen = _doc(im.BatteryMpc.solve_scenarios)
    for word in ("(S, h)", "weights", "currency per kWh", "Raises", "NonFiniteError"):
        assert word in scen, (word, scen)
    assert _doc(_core.solve_dare) and "Raises" in _doc(_core.solve_dare)


def _stub_sync() -> types.ModuleType:
    path = Path(__file__).resolve().parents[1] / "scripts" / "sync_core_stub_docs.py"
    spec = importlib.util.spec_from_file_location("sync_core_stub_docs", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stub_docstrings_are_the_runtime_ones() -> None:
    sync = _stub_sync()
    stale = sync.first_mismatch(sync.STUB.read_text(encoding="utf-8"), _core)
    assert stale is None, f"_core.pyi: the docstring of {stale} is stale; run python scripts/sync_core_stub_docs.py"


def test_stub_sync_names_the_first_stale_docstring_and_rewrites_it() -> None:
    sync = _stub_sync()
    class_doc = sync.render(inspect.cleandoc(_doc(_core.BatteryPlan)), "    ")
    stub = (
        "class BatteryPlan:\n"
        f"    {class_doc}\n\n"
        "    def __new__(cls) -> BatteryPlan:\n"
        '        """A constructor docstring pyo3 never shows."""\n'
        "    @property\n"
        "    def cost(self) -> float: ...\n"
        "    @property\n"
        "    def status(self) -> str:\n"
        '        """stale"""\n'
    )
    assert sync.first_mismatch(stub, _core) == "BatteryPlan.__new__"
    synced = sync.synced(stub, _core)
    assert sync.first_mismatch(synced, _core) is None
    assert "def __new__(cls) -> BatteryPlan: ...\n" in synced
    assert sync.render(inspect.cleandoc(_doc(_core.BatteryPlan.status)), "        ") in synced
    assert '"""stale"""' not in synced and "def cost(self) -> float:\n" in synced
    with pytest.raises(LookupError, match=r"BatteryPlan\.nonexistent"):
        sync.synced(stub + "    def nonexistent(self) -> None: ...\n", _core)
