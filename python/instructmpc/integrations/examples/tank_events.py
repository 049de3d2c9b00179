"""The tank example's world: inflow events, the operator's messages about them, and the scenarios.

An episode is ``T`` one-minute steps. Now and then an *event* happens: a **surge** (an upstream
gate opens; storm water flows into the tank, +1.3 to +1.9 m³/min) or a **draw** (the fire brigade
or the irrigation pumps take water out of the tank, -1.1 to -1.5 m³/min), each lasting 4 to 6
minutes. The operator announces an event :data:`LEAD` minutes before it starts and keeps
reporting while it lasts, one message per minute; the disturbance itself is the event's
plateau plus a small noise (±0.05 m³/min).

Each step's message is in one of five *phases*, which are the L2D's scenarios:

=============  =============================================================
``quiet``      nothing within the next :data:`LEAD` minutes
``surge soon`` a surge starts in 1 to 3 minutes (the message says when)
``surge now``  a surge is flowing in at this minute
``draw soon``  a draw starts in 1 to 3 minutes
``draw now``   a draw is taking water out at this minute
=============  =============================================================

A scenario's trajectory is the mean of the historical disturbance windows whose step was in that
phase (:func:`scenario_library`): ``surge soon`` averages the onsets in 1, 2 and 3 minutes, and
``surge now`` the windows at every minute of a surge, so each is the expected window given the
phase, not one event's exact timing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError, check_int
from ...l2d.scenarios import ScenarioLibrary

__all__ = [
    "CALIBRATION",
    "EXAMPLES",
    "KINDS",
    "LEAD",
    "PHASES",
    "SCENARIO_SETS",
    "TASKS",
    "TankEpisode",
    "episode",
    "kind",
    "label",
    "scenario_library",
    "windows",
]

#: The five phases of the messages (the true labels).
PHASES: tuple[str, ...] = ("quiet", "surge soon", "surge now", "draw soon", "draw now")
#: The three kinds of event, the example's default scenario set: a phase without its timing.
KINDS: tuple[str, ...] = ("quiet", "surge", "draw")
#: Minutes between an event's announcement and its start.
LEAD = 3
#: First line of every prompt, per scenario set.
TASKS: dict[str, str] = {
    "kinds": (
        "Water tank operations log. Is water about to flow into the tank (surge), "
        "out of the tank (draw), or nothing (quiet)"
    ),
    "phases": (
        "Water tank operations log. Classify each message: quiet (nothing planned), surge soon or surge now "
        "(extra water flowing into the tank), draw soon or draw now (water taken out of the tank)"
    ),
}
#: The scenario sets: their names.
SCENARIO_SETS: dict[str, tuple[str, ...]] = {"kinds": KINDS, "phases": PHASES}
#: Content-free messages for contextual calibration (the model's bias toward some names).
CALIBRATION: tuple[str, ...] = ("N/A", "", "Message.")

_QUIET = (
    "{clock} status: all quiet at the tank, nothing is scheduled.",
    "{clock}: routine operation, no release upstream and no withdrawal planned.",
    "{clock} shift note: normal running, nothing to report.",
    "{clock}: the tank is on its usual schedule, no events expected.",
)
_SURGE_SOON = (
    "{clock} warning: the upstream gate opens, extra water reaches the tank in {n} minutes.",
    "{clock}: heavy rain upstream, storm water will arrive at the tank in about {n} minutes.",
    "{clock} notice: the dam will release water into the tank in {n} minutes.",
)
_SURGE_NOW = (
    "{clock}: storm water is pouring into the tank right now.",
    "{clock} alert: the upstream release is flowing into the tank at this moment.",
    "{clock}: extra inflow from the dam is filling the tank now.",
)
_DRAW_SOON = (
    "{clock} notice: the fire brigade will start drawing water from the tank in {n} minutes.",
    "{clock}: the irrigation pumps switch on in {n} minutes and will take water out of the tank.",
    "{clock} warning: a tanker truck will pump water out of the tank in about {n} minutes.",
)
_DRAW_NOW = (
    "{clock}: the fire brigade is drawing water from the tank right now.",
    "{clock} alert: the irrigation pumps are taking water out of the tank at this moment.",
    "{clock}: a tanker truck is pumping water out of the tank now.",
)
_TEMPLATES: dict[str, tuple[str, ...]] = {
    "quiet": _QUIET,
    "surge soon": _SURGE_SOON,
    "surge now": _SURGE_NOW,
    "draw soon": _DRAW_SOON,
    "draw now": _DRAW_NOW,
}

_EXAMPLE_PHASES: tuple[tuple[str, str], ...] = (
    ("05:10 status: all quiet at the tank, nothing is scheduled.", "quiet"),
    ("05:20 warning: the upstream gate opens, extra water reaches the tank in 2 minutes.", "surge soon"),
    ("05:30: storm water is pouring into the tank right now.", "surge now"),
    ("05:40 notice: the fire brigade will start drawing water from the tank in 3 minutes.", "draw soon"),
    ("05:50: the fire brigade is drawing water from the tank right now.", "draw now"),
)
#: Few-shot examples placed before every query, per scenario set: one per phase, written in the
#: same style as the episodes' messages but at clock times no episode uses (hour 05).
EXAMPLES: dict[str, tuple[tuple[str, str], ...]] = {
    "phases": _EXAMPLE_PHASES,
    "kinds": tuple((c, p.split()[0]) for c, p in _EXAMPLE_PHASES),
}


def kind(phase: str) -> str:
    """The kind of event of a phase (``"surge soon"`` -> ``"surge"``)."""
    return phase.split()[0]


def label(phase: str, scenarios: str) -> str:
    """A phase's name in the scenario set ``scenarios`` (``"kinds"`` or ``"phases"``)."""
    if scenarios not in SCENARIO_SETS:
        raise InvalidArgumentError("scenarios", f"must be one of {sorted(SCENARIO_SETS)}, got {scenarios!r}")
    return kind(phase) if scenarios == "kinds" else phase


@dataclass(frozen=True)
class TankEpisode:
    """One episode of the tank world.

    Attributes:
        inflow: ``(T,)`` the disturbance ``d_t`` in m³/min (positive into the tank), constant over
            minute ``t``.
        phases: ``T`` phase names (:data:`PHASES`), the true label of each step's message.
        texts: ``T`` operator messages, the L2D's contexts.
    """

    inflow: NDArray[np.float64]
    phases: tuple[str, ...]
    texts: tuple[str, ...]

    @property
    def T(self) -> int:
        """Number of steps."""
        return len(self.phases)


def episode(rng: np.random.Generator, T: int, *, start_hour: int = 8) -> TankEpisode:
    """Draw an episode of ``T`` minutes: events, disturbance, phases and messages.

    Events are separated by quiet gaps of 6 to 14 minutes (the first one starts after 4 to 10
    quiet minutes); surge and draw are equally likely.

    Raises:
        InvalidArgumentError: ``T`` is not an int ``>= 1``.
    """
    check_int("T", T)
    inflow = rng.normal(0.0, 0.05, T)
    phases = ["quiet"] * T
    lead: list[int | None] = [None] * T  # minutes to the event's start, for the "soon" messages
    t = int(rng.integers(4, 11))
    while t < T:
        kind = "surge" if rng.random() < 0.5 else "draw"
        size = rng.uniform(1.3, 1.9) if kind == "surge" else -rng.uniform(1.1, 1.5)
        dur = int(rng.integers(4, 7))
        for j in range(t, min(t + dur, T)):
            inflow[j] += size
            phases[j] = f"{kind} now"
        for n in range(1, LEAD + 1):
            if 0 <= t - n < T and phases[t - n] == "quiet":
                phases[t - n], lead[t - n] = f"{kind} soon", n
        t += dur + int(rng.integers(6, 15))
    texts = []
    for j, ph in enumerate(phases):
        minute = start_hour * 60 + j
        clock = f"{(minute // 60) % 24:02d}:{minute % 60:02d}"
        tpl = _TEMPLATES[ph][int(rng.integers(len(_TEMPLATES[ph])))]
        texts.append(tpl.format(clock=clock, n=lead[j]))
    return TankEpisode(inflow, tuple(phases), tuple(texts))


_DESCRIPTIONS = {
    "quiet": "nothing within the next minutes",
    "surge soon": f"a surge starts in 1 to {LEAD} minutes",
    "surge now": "a surge is flowing in",
    "draw soon": f"a draw starts in 1 to {LEAD} minutes",
    "draw now": "a draw is taking water out",
    "surge": f"a surge starts within {LEAD} minutes or is flowing in",
    "draw": f"a draw starts within {LEAD} minutes or is taking water out",
}


def windows(inflow: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """``(T, k, 1)`` windows ``d_{t..t+k-1}``, zero past the episode's end (nothing flows then)."""
    padded = np.concatenate([inflow, np.zeros(k)])
    return np.stack([padded[t : t + k] for t in range(len(inflow))])[:, :, None]


def scenario_library(
    k: int, scenarios: str = "kinds", *, episodes: int = 200, T: int = 120, seed: int = 2024
) -> ScenarioLibrary:
    """The scenarios' ``(k, 1)`` inflow trajectories (m³/min), each the mean of the historical
    windows of its label (:func:`label`) over ``episodes`` simulated episodes (a history separate
    from the evaluation episodes: another seed).

    Raises:
        InvalidArgumentError: ``k``, ``episodes`` or ``T`` is not a positive int, an unknown
            scenario set, or a label never occurs (too little history).
    """
    label("quiet", scenarios)  # checks the scenario set
    check_int("k", k)
    check_int("episodes", episodes)
    check_int("T", T)
    if k > T:
        raise InvalidArgumentError("T", f"history episodes of {T} steps are shorter than the horizon {k}")
    rng = np.random.default_rng(seed)
    wins, labels = [], []
    for _ in range(episodes):
        ep = episode(rng, T)
        # windows that run past the episode's end are left out: their zero tail is not history
        wins.append(windows(ep.inflow, k)[: T - k + 1])
        labels += [label(ph, scenarios) for ph in ep.phases[: T - k + 1]]
    return ScenarioLibrary.from_windows(
        np.concatenate(wins),
        labels,
        SCENARIO_SETS[scenarios],
        descriptions={n: _DESCRIPTIONS[n] for n in SCENARIO_SETS[scenarios]},
        metadata={"unit": "m3/min", "episodes": episodes, "T": T, "seed": seed, "scenarios": scenarios},
    )
