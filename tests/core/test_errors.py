"""The error classes: structured attributes on errors raised by the Rust core, one constructor
convention across ``instructmpc.errors`` and ``instructmpc.l2d.errors``, classes imported once
by the extension; and the binding defects fixed with them (a shared LqMpc behind TheoryCore,
battery defaults and ranges in the core)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import instructmpc as im
import instructmpc.errors as errors
import instructmpc.l2d.errors as l2d_errors
from instructmpc._core import TheoryCore

A = np.array([[1.0, 0.2], [0.0, 1.0]])
B = np.array([[0.0], [0.2]])
Q, R = np.eye(2), np.eye(1)


def test_rust_errors_carry_argument_and_message() -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=3)
    with pytest.raises(errors.ShapeError) as info:
        mpc.rollout(np.zeros(2), np.zeros((5, 3)), np.zeros((5, 3, 2)))
    err = info.value
    assert err.argument == "w" and not err.message.startswith("w:")
    assert str(err) == f"w: {err.message}"


def test_nonfinite_error_has_the_flat_index() -> None:
    w = np.zeros((4, 2))
    w[2, 1] = np.inf
    with pytest.raises(errors.NonFiniteError) as info:
        im.LqMpc(A, B, Q, R, horizon=3).optimal_cost(np.zeros(2), w)
    assert info.value.argument == "w" and info.value.index == 2 * 2 + 1


def test_horizon_error_has_the_value() -> None:
    with pytest.raises(errors.InvalidHorizonError) as info:
        im.LqMpc(A, B, Q, R, horizon=-2)
    assert info.value.argument == "horizon" and info.value.value == -2


def test_not_stabilizable_error_has_the_residual_and_spectral_radius() -> None:
    # an unstable mode (2) that B cannot reach: no stabilizing solution
    with pytest.raises(errors.NotStabilizableError) as info:
        im.solve_dare(np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))
    err = info.value
    assert err.argument is None and isinstance(err.residual, float) and isinstance(err.spectral_radius, float)
    assert "stabiliz" in err.message


def test_exception_classes_are_imported_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """The extension keeps the classes it imported; it does not look them up by name per error."""
    mpc = im.LqMpc(A, B, Q, R, horizon=3)
    original = errors.ShapeError
    with pytest.raises(original):
        mpc.act(np.zeros(5))

    class Impostor(Exception):
        pass

    monkeypatch.setattr(errors, "ShapeError", Impostor)
    with pytest.raises(original) as info:
        mpc.act(np.zeros(5))
    assert type(info.value) is original


# Classes whose first slots are not (argument, message): what failed is a URL (the served
# model's errors) or the instruction's length; they have their own tests below.
OWN_CONSTRUCTOR = (errors.ServerError, errors.InstructionTooLongError, errors.MissingExtraError)
ALL_CLASSES = [
    c
    for c in dict.fromkeys(
        [getattr(errors, n) for n in errors.__all__] + [getattr(l2d_errors, n) for n in l2d_errors.__all__]
    )
    if isinstance(c, type) and issubclass(c, Exception) and not issubclass(c, (Warning, *OWN_CONSTRUCTOR))
]


def test_one_root_above_every_error_and_warning() -> None:
    """Every exception class of the package derives from ``im.InstructMPCError``, every warning from
    ``im.InstructMPCWarning``, and today's edges hold (served errors are scoring errors, input errors
    are ``ValueError``s)."""
    classes = [c for c in (getattr(errors, n) for n in errors.__all__) if isinstance(c, type)]
    assert len(classes) > 30
    for c in classes:
        root = errors.InstructMPCWarning if issubclass(c, Warning) else errors.InstructMPCError
        assert issubclass(c, root), c
    assert issubclass(errors.MpcError, im.InstructMPCError) and issubclass(errors.L2DError, im.InstructMPCError)
    assert issubclass(errors.ServerError, errors.ScoringError)
    assert issubclass(errors.ServerTimeoutError, TimeoutError)
    assert issubclass(errors.LoopInputError, ValueError) and issubclass(errors.InvalidArgumentError, ValueError)
    assert issubclass(errors.ScoringFallbackWarning, RuntimeWarning)
    assert issubclass(errors.AdapterFallbackWarning, UserWarning)
    from instructmpc.l2d import served
    from instructmpc.loop import errors as loop_errors

    # the old homes re-export the very same classes
    assert served.ServerError is errors.ServerError and loop_errors.LoopError is errors.LoopError
    assert l2d_errors.InvalidArgumentError is im.InvalidArgumentError


def test_served_and_console_errors_keep_their_constructors() -> None:
    err = errors.ServerHTTPError("http://h/v1", "bad gateway", 502, "body")
    assert (err.url, err.reason, err.status, err.body) == ("http://h/v1", "bad gateway", 502, "body")
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is errors.ServerHTTPError and str(back) == str(err) == "bad gateway (http://h/v1)"
    missing = errors.MissingExtraError("torch", "llm")
    assert isinstance(missing, ImportError) and missing.name == "torch" and "instructmpc[llm]" in str(missing)
    assert pickle.loads(pickle.dumps(missing)).extra == "llm"
    long = errors.InstructionTooLongError(600, 500)
    assert (long.length, long.limit, long.argument) == (600, 500, "text") and isinstance(long, ValueError)


@pytest.mark.parametrize(
    ("value", "kwargs", "ok"),
    [
        (3, {}, True),
        (np.int64(3), {}, True),
        (0, {}, False),
        (0, {"minimum": 0}, True),
        (True, {"minimum": 0}, False),
        (2.0, {}, False),
        (None, {}, False),
        (None, {"allow_none": True}, True),
        (70000, {"minimum": 0, "maximum": 65535}, False),
    ],
)
def test_check_int(value: object, kwargs: dict, ok: bool) -> None:
    if ok:
        assert errors.check_int("n", value, **kwargs) == value
    else:
        with pytest.raises(errors.InvalidArgumentError) as info:
            errors.check_int("n", value, **kwargs)
        assert info.value.argument == "n" and repr(value) in info.value.message


@pytest.mark.parametrize(
    ("value", "kwargs", "ok"),
    [
        (1.5, {}, True),
        (2, {"minimum": 0, "strict_minimum": True}, True),
        (0.0, {"minimum": 0, "strict_minimum": True}, False),
        (float("nan"), {}, False),
        (float("inf"), {}, False),
        (True, {}, False),
        ("1", {}, False),
        (1.1, {"maximum": 1}, False),
    ],
)
def test_check_real(value: object, kwargs: dict, ok: bool) -> None:
    if ok:
        assert errors.check_real("x", value, **kwargs) == float(value)  # type: ignore[arg-type]
    else:
        with pytest.raises(errors.InvalidArgumentError) as info:
            errors.check_real("x", value, error=errors.InvalidArgumentError, **kwargs)
        assert info.value.argument == "x"
    with pytest.raises(errors.InvalidParameterError):
        errors.check_real("x", float("nan"), error=errors.InvalidParameterError)


@pytest.mark.parametrize("cls", ALL_CLASSES, ids=lambda c: c.__name__)
def test_one_constructor_convention(cls: type) -> None:
    """``Cls(argument, message)`` everywhere, fields as attributes, pickling keeps them."""
    err = cls("depth", "must be positive")
    assert err.message == "must be positive"
    if cls is l2d_errors.ModelLoadError:  # the file that failed takes the first slot
        assert err.path == "depth" and err.argument is None
    else:
        assert err.argument == "depth"
        assert "depth" in str(err) and "must be positive" in str(err)
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is cls and str(back) == str(err) and back.__dict__ == err.__dict__
    one = cls("something failed")  # the one-string form
    assert one.message in ("something failed", "") and (cls is l2d_errors.ModelLoadError or one.argument is None)


def test_existing_call_forms_keep_their_text() -> None:
    assert str(l2d_errors.InvalidArgumentError("days", "must be >= 1")) == "invalid argument `days`: must be >= 1"
    assert str(l2d_errors.ScenarioError("names", "must be unique")) == "invalid argument `names`: must be unique"
    load = l2d_errors.ModelLoadError("/m", "no such file or directory")
    assert load.path == "/m" and str(load) == "could not load language model from '/m': no such file or directory"
    assert isinstance(load, OSError)
    assert str(errors.InvalidParameterError("soc: must lie in [0, 1]")) == "soc: must lie in [0, 1]"
    details = errors.NotStabilizableError(None, "no solution", residual=1.5, spectral_radius=2.0)
    assert (details.residual, details.spectral_radius, str(details)) == (1.5, 2.0, "no solution")
    assert errors.NonFiniteError("w", "has NaN", 3).index == 3
    assert errors.ConvergenceError(None, "stopped", iterations=7, residual=1e-3).iterations == 7
    assert errors.SolverError(None, "failed", status="MaxIterations").status == "MaxIterations"


def test_theory_core_shares_the_controller() -> None:
    mpc = im.LqMpc(A, B, Q, R, horizon=3)
    core = TheoryCore.from_mpc(mpc)
    assert core.mpc is mpc and core.horizon == 3 and core.state_dim == 2
    own = TheoryCore(A, B, Q, R, 3)
    assert isinstance(own.mpc, im.LqMpc) and own.mpc is own.mpc
    np.testing.assert_array_equal(own.mpc.P, mpc.P)
    w = np.random.default_rng(0).normal(size=(6, 2))
    np.testing.assert_array_equal(core.disturbance_sums(w), own.disturbance_sums(w))
    with pytest.raises(TypeError):
        TheoryCore.from_mpc(np.eye(2))  # type: ignore[arg-type]


def test_battery_defaults_and_ranges_come_from_the_core() -> None:
    b = im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=2.0)
    assert (b.dt_h, b.efficiency, b.spill_penalty, b.regularization, b.max_iter) == (1.0, 0.95, 0.01, 1e-3, 200)
    assert im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=2.0, max_iter=100_000).max_iter == 100_000
    for bad in (0, 100_001, -5, 2**62):
        with pytest.raises(errors.InvalidParameterError) as info:
            im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=2.0, max_iter=bad)
        assert info.value.argument == "max_iter"
    with pytest.raises(errors.InvalidParameterError) as info:
        im.BatteryMpc(horizon=4, capacity_kwh=10.0, max_power_kw=2.0, max_iter=True)
    assert info.value.argument == "max_iter"


def test_require_extra_names_the_extra_only_for_the_missing_module() -> None:
    assert errors.require_extra("json", "x").dumps([1]) == "[1]"
    with pytest.raises(errors.MissingExtraError) as info:
        errors.require_extra("no_such_module_instructmpc_test.sub", "gym")
    assert info.value.module == "no_such_module_instructmpc_test" and info.value.extra == "gym"
    assert "`gym` extra" in str(info.value)
