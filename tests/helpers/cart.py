"""The loop tests' own plant: a cart (position, velocity) pushed or pulled, with its scenario
library and task line, shared by the tests that run the loop on it."""

from __future__ import annotations

import numpy as np

A = np.array([[1.0, 0.5], [0.0, 1.0]])
B = np.array([[0.0], [0.5]])
Q = np.diag([1.0, 0.1])
R = np.array([[0.1]])
K = 3  # the MPC horizon and the scenarios' length
SCEN = {
    "calm": np.zeros((K, 2)),
    "push": np.array([[0, 1.0], [0, 0], [0, 0]]),
    "pull": np.array([[0, -1.0], [0, 0], [0, 0]]),
}
TASK = "Forecast of the force on a cart"
