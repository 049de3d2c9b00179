"""solve_dare against scipy.linalg.solve_discrete_are, hard cases, and unsolvable ones."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl

import instructmpc as im


def _random_system(rng: np.random.Generator, n: int, m: int):
    # Spectral radius in [0.3, 2.5]: stable and unstable A alike; random B is controllable
    # with probability one, random C'C of full or partial rank keeps (A, Q^1/2) detectable
    # generically when rank >= 1 (checked below by scipy's own success).
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.3, 2.5) / max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    B = rng.standard_normal((n, m))
    rank = rng.integers(1, n + 1)
    C = rng.standard_normal((rank, n))
    Q = C.T @ C
    L = rng.standard_normal((m, m))
    R = L @ L.T + 0.1 * np.eye(m)
    return A, B, Q, R


def _rel(P: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(P - ref) / max(np.linalg.norm(ref), 1e-300))


def _residual(A, B, Q, R, P) -> float:
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    apa = A.T @ P @ A
    res = apa - P - A.T @ P @ B @ K + Q
    return float(np.linalg.norm(res) / (np.linalg.norm(Q) + np.linalg.norm(apa) + np.linalg.norm(P)))


def _polished_scipy(A, B, Q, R) -> np.ndarray:
    """scipy's solution after two Newton steps (each a scipy Stein solve). On problems with
    cond(P) ~ 1e8 scipy alone leaves relative residuals ~1e-8, so its raw answer is not a
    reference to 1e-8; polishing it with an independent method makes it one."""
    P = sl.solve_discrete_are(A, B, Q, R)
    for _ in range(2):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        F = A - B @ K
        res = Q + A.T @ P @ F - P
        P = P + sl.solve_discrete_lyapunov(F.T, (res + res.T) / 2)
        P = (P + P.T) / 2
    return P


def _closed_loop_radius(A, B, R, P) -> float:
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return float(np.abs(np.linalg.eigvals(A - B @ K)).max())


def test_random_systems_match_scipy() -> None:
    rng = np.random.default_rng(20261212)
    checked = 0
    while checked < 220:
        n = int(rng.integers(1, 31))
        m = int(rng.integers(1, n + 1))
        A, B, Q, R = _random_system(rng, n, m)
        ref = sl.solve_discrete_are(A, B, Q, R)
        # Use only cases where scipy's answer is itself a verified stabilizing solution.
        if not np.all(np.isfinite(ref)) or _closed_loop_radius(A, B, R, ref) >= 1 - 1e-9:
            continue
        P = im.solve_dare(A, B, Q, R)
        assert _rel(P, _polished_scipy(A, B, Q, R)) <= 1e-8, (n, m)
        # Never less accurate than scipy itself, measured by the DARE residual.
        assert _residual(A, B, Q, R, P) <= max(_residual(A, B, Q, R, ref), 1e-13), (n, m)
        if _residual(A, B, Q, R, ref) <= 1e-12:
            assert _rel(P, ref) <= 1e-8, (n, m)
        checked += 1


@pytest.mark.parametrize(
    "name",
    ["rotation_on_unit_circle", "integrators", "near_unit_circle", "singular_q", "strongly_unstable", "robot"],
)
def test_hard_cases_match_scipy(name: str, robot_lq) -> None:
    th = 0.7
    if name == "rotation_on_unit_circle":
        A = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        B, Q, R = np.array([[1.0], [0.0]]), np.eye(2), np.eye(1)
    elif name == "integrators":
        A = np.eye(3) + np.diag([1.0, 1.0], 1)  # triple eigenvalue 1, Jordan block
        B, Q, R = np.array([[0.0], [0.0], [1.0]]), np.diag([1.0, 0, 0]), np.eye(1)
    elif name == "near_unit_circle":
        A = np.diag([1 - 1e-9, -(1 + 1e-9), 1 + 1e-6])
        B, Q, R = np.array([[1.0, 0], [0, 1.0], [1.0, 1.0]]), np.eye(3), np.eye(2)
    elif name == "singular_q":
        A = np.array([[1.2, 1.0], [0.0, 0.5]])
        B, Q, R = np.array([[0.0], [1.0]]), np.diag([1.0, 0.0]), np.eye(1) * 0.1
    elif name == "strongly_unstable":
        rng = np.random.default_rng(3)
        A = np.diag([3.0, -2.5, 1.8, 0.2]) + 0.1 * rng.standard_normal((4, 4))
        B, Q, R = rng.standard_normal((4, 2)), np.eye(4), np.eye(2)
    else:
        A, B, Q, R = robot_lq
    P = im.solve_dare(A, B, Q, R)
    assert _rel(P, _polished_scipy(A, B, Q, R)) <= 1e-8
    assert _rel(P, sl.solve_discrete_are(A, B, Q, R)) <= 1e-8
    assert _closed_loop_radius(A, B, R, P) < 1


@pytest.mark.parametrize(
    ("A", "B", "Q"),
    [
        # Unstable mode that B cannot reach.
        (np.diag([2.0, 1.5]), np.array([[1.0], [0.0]]), np.eye(2)),
        # Uncontrollable mode on the unit circle (weighted by Q): no stabilizing solution.
        (np.eye(2), np.array([[1.0], [0.0]]), np.eye(2)),
        # Unobservable mode on the unit circle with Q = 0: P = 0 is not stabilizing.
        (np.eye(1), np.eye(1), np.zeros((1, 1))),
    ],
)
def test_unsolvable_raise(A, B, Q) -> None:
    with pytest.raises(im.NotStabilizableError) as info:
        im.solve_dare(A, B, Q, np.eye(B.shape[1]))
    assert isinstance(info.value, ValueError)
    assert "residual" in str(info.value)


def test_bad_inputs(robot_lq) -> None:
    A, B, Q, R = robot_lq
    with pytest.raises(im.NotPositiveDefiniteError, match="R"):
        im.solve_dare(A, B, Q, -R)
    with pytest.raises(im.NotPositiveDefiniteError, match="Q"):
        im.solve_dare(A, B, -Q, R)
    Qa = Q.copy()
    Qa[0, 1] = 1.0
    with pytest.raises(im.NotPositiveDefiniteError, match="symmetric"):
        im.solve_dare(A, B, Qa, R)
    An = A.copy()
    An[2, 3] = np.inf
    with pytest.raises(im.NonFiniteError, match="A"):
        im.solve_dare(An, B, Q, R)
    with pytest.raises(im.ShapeError, match="B"):
        im.solve_dare(A, B[:3], Q, R)
    with pytest.raises(im.ShapeError, match="A"):
        im.solve_dare(A[0], B, Q, R)
    with pytest.raises(im.InvalidParameterError, match="A"):
        im.solve_dare(A.astype(complex), B, Q, R)


def test_integer_and_list_inputs_are_converted(robot_lq) -> None:
    A, B, _, R = robot_lq
    P = im.solve_dare(A.tolist(), B, np.eye(4, dtype=np.int64), R.astype(np.float32))
    assert np.allclose(P, sl.solve_discrete_are(A, B, np.eye(4), R.astype(np.float32).astype(float)), rtol=1e-8)
