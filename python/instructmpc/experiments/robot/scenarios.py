"""The robot's scenario sets, estimated from simulated history of the plant (:mod:`instructmpc.envs.robot`).

The paper's set (:func:`build_scenario_library`): one scenario per compass direction, "a gust
hits *now*", plus calm (:data:`SCENARIO_NAMES`). It cannot use a gust announced one step ahead
(the only right answer then is ``calm``) nor its announced strength.

The factored set (:func:`build_factored_scenarios`) carries what the text says: a scenario is
``(direction, timing, strength)``: the gust comes from ``direction`` (8 compass octants, or
``calm``), hits ``now`` (offset 0 of the window) or ``next`` step (offset 1), and is ``light``
(|Z| < 20), ``moderate`` (< 40) or ``strong``. The three factors are scored by three L2D modules
(single-token names each, one forward pass per module), whose product is the joint scenario; the
joint trajectories are estimated from history, one mean window per combination (calm has one
trajectory, repeated over timing and strength).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...envs.robot import CALM, COMPASS, RobotEpisode, RobotTracking, compass_direction
from ...errors import InvalidArgumentError
from ...l2d.scenarios import ScenarioLibrary

__all__ = [
    "SCENARIO_NAMES",
    "STRENGTHS",
    "TIMINGS",
    "FactoredScenarios",
    "build_factored_scenarios",
    "build_scenario_library",
    "factored_labels",
    "gust_strength",
    "windows",
]

#: Scenario names, in library order: calm first, then the 8 compass directions the gust comes from.
SCENARIO_NAMES: tuple[str, ...] = (
    CALM,
    "north",
    "northeast",
    "east",
    "southeast",
    "south",
    "southwest",
    "west",
    "northwest",
)


def gust_strength(z: NDArray[np.float64]) -> str:
    """``"light"`` (|Z| < 20), ``"moderate"`` (< 40) or ``"strong"``."""
    mag = float(np.hypot(z[0], z[1]))
    return "light" if mag < 20 else ("moderate" if mag < 40 else "strong")


def windows(w: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """``(T, k, n)`` windows ``w_{t..t+k-1}``, zero-padded past the end."""
    T, n = w.shape
    padded = np.concatenate([w, np.zeros((k, n))], axis=0)
    return np.stack([padded[t : t + k] for t in range(T)])


def build_scenario_library(env: RobotTracking, k: int = 10, episodes: int = 200, seed: int = 12345) -> ScenarioLibrary:
    """Estimate the robot scenarios from ``episodes`` simulated historical episodes.

    Each step ``t <= T-k`` of history is labelled with its ground-truth scenario (the compass
    direction of the gust hitting at ``t``, or calm); a scenario's trajectory is the mean of the
    windows ``w_{t..t+k-1}`` with that label. So ``w^north[0]`` holds the mean kick of a northern
    gust and offsets ``j >= 1`` the mean of what follows (path increments, other gusts, ~0 on
    average), i.e. the scenario for time ``t`` encodes the gust expected at offset 0.
    """
    rng = np.random.default_rng(seed)
    wins: list[NDArray[np.float64]] = []
    labels: list[str] = []
    for _ in range(episodes):
        ep = env.episode(rng)
        win = windows(ep.w, k)
        last = env.T - k
        wins.append(win[: last + 1])
        labels.extend(ep.labels[: last + 1])
    return ScenarioLibrary.from_windows(
        np.concatenate(wins),
        labels,
        SCENARIO_NAMES,
        descriptions={CALM: "no gust at this step", **{d: f"a gust from the {d} hits at this step" for d in COMPASS}},
        metadata={"env": "robot", "k": k, "history_episodes": episodes, "seed": seed, "T": env.T},
    )


TIMINGS: tuple[str, ...] = ("now", "next")
STRENGTHS: tuple[str, ...] = ("light", "moderate", "strong")


def factored_labels(ep: RobotEpisode, wind: NDArray[np.float64] | None = None) -> list[tuple[str, str, str]]:
    """``(direction, timing, strength)`` at every step: a gust at ``t`` is ``now``, a gust at
    ``t + 1`` (and none at ``t``) is ``next``; other steps are ``("calm", "now", "light")``."""
    z = ep.wind if wind is None else wind
    T = len(ep.labels)
    gusts = set(ep.gusts)
    out = []
    for t in range(T):
        g = t if t in gusts else (t + 1 if t + 1 in gusts else None)
        if g is None:
            out.append((CALM, TIMINGS[0], STRENGTHS[0]))
        else:
            out.append((compass_direction(z[g]), "now" if g == t else "next", gust_strength(z[g])))
    return out


@dataclass(frozen=True)
class FactoredScenarios:
    """The three factors and the joint trajectories.

    Attributes:
        directions: ``calm`` + 8 compass directions (the paper's names, same order).
        joint: ``(9, 2, 3, k, n)`` mean window per ``(direction, timing, strength)``.
        counts: ``(9, 2, 3)`` historical windows per combination.
        direction_library: per-direction marginal trajectories (the direction module's own).
        timing_trajectories, strength_trajectories: marginal means over gust windows (the other
            modules' own trajectories; the loop uses :attr:`joint`).
    """

    directions: tuple[str, ...]
    joint: NDArray[np.float64]
    counts: NDArray[np.int64]
    direction_library: ScenarioLibrary
    timing_trajectories: dict[str, NDArray[np.float64]]
    strength_trajectories: dict[str, NDArray[np.float64]]

    def names(self) -> list[str]:
        """Joint names ``"north next strong"`` in :attr:`joint` order (flattened)."""
        return [f"{d} {t} {s}" for d in self.directions for t in TIMINGS for s in STRENGTHS]

    def trajectory(self, direction: str, timing: str, strength: str) -> NDArray[np.float64]:
        return self.joint[self.directions.index(direction), TIMINGS.index(timing), STRENGTHS.index(strength)]


def build_factored_scenarios(
    env: RobotTracking, k: int = 10, episodes: int = 200, seed: int = 12345
) -> FactoredScenarios:
    """Estimate the factored scenarios from ``episodes`` simulated historical episodes (the same
    history as :func:`build_scenario_library` for equal arguments)."""
    rng = np.random.default_rng(seed)
    dirs = SCENARIO_NAMES
    S = (len(dirs), len(TIMINGS), len(STRENGTHS))
    sums = np.zeros((*S, k, 4))
    counts = np.zeros(S, dtype=np.int64)
    for _ in range(episodes):
        ep = env.episode(rng)
        win = windows(ep.w, k)
        for t, (d, tm, st) in enumerate(factored_labels(ep)[: env.T - k + 1]):
            idx = (dirs.index(d), TIMINGS.index(tm), STRENGTHS.index(st))
            if d == CALM:
                sums[0] += win[t]  # calm: one trajectory for every timing and strength
                counts[0] += 1
            else:
                sums[idx] += win[t]
                counts[idx] += 1
    if (counts == 0).any():
        missing = [f"{dirs[i]} {TIMINGS[j]} {STRENGTHS[m]}" for i, j, m in zip(*np.nonzero(counts == 0), strict=True)]
        raise InvalidArgumentError("episodes", f"too little history: no window of {missing[:3]}; use more episodes")
    joint = sums / counts[..., None, None]
    gust = joint[1:]
    dir_traj = np.concatenate([joint[:1, 0, 0], (sums[1:].sum((1, 2)) / counts[1:].sum((1, 2))[:, None, None])])
    lib = ScenarioLibrary(
        names=dirs,
        trajectories=dir_traj,
        counts=counts.sum((1, 2)) // np.where(np.arange(len(dirs)) == 0, len(TIMINGS) * len(STRENGTHS), 1),
        descriptions={CALM: "no gust this step or the next", **{d: f"a gust from the {d}" for d in COMPASS}},
        metadata={"env": "robot", "k": k, "history_episodes": episodes, "seed": seed, "T": env.T, "factored": True},
    )
    return FactoredScenarios(
        directions=dirs,
        joint=joint,
        counts=counts,
        direction_library=lib,
        timing_trajectories={tm: gust[:, j].mean((0, 1)) for j, tm in enumerate(TIMINGS)},
        strength_trajectories={st: gust[:, :, m].mean((0, 1)) for m, st in enumerate(STRENGTHS)},
    )
