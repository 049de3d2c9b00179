"""Every public name of ``instructmpc`` (its ``__all__``) and every public method and property of
the Rust binding classes carries a docstring at runtime, so ``help(im.LqMpc.rollout)`` tells a
user the arguments, shapes, units and errors."""

from __future__ import annotations

import inspect
import types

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
