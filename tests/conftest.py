"""Shared fixtures and the hypothesis profiles (CI runs the fuzzers with more examples)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture(scope="session")
def robot_lq() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A, B, Q, R of the paper's robot-tracking plant."""
    A = np.array([[1, 0, 0.2, 0], [0, 1, 0, 0.2], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    B = np.array([[0, 0], [0, 0], [0.2, 0], [0, 0.2]])
    Q = np.diag([1.0, 1.0, 0.0, 0.0])
    R = 1e-2 * np.eye(2)
    return A, B, Q, R
