"""Application 1 of the paper: 2-D robot tracking of an astroid path under wind gusts.

State ``x_t = [p_t - y_t ; v_t]`` (position error, m; velocity, m/step units of the paper),
input ``u_t`` (2,), dynamics ``x_{t+1} = A x_t + B u_t + w_t`` with

    A = [[1,0,.2,0],[0,1,0,.2],[0,0,1,0],[0,0,0,1]],   B = [[0,0],[0,0],[.2,0],[0,.2]],
    Q = diag(1,1,0,0),   R = diag(1e-2, 1e-2),
    w_t = A ȳ_t - ȳ_{t+1} + [0, 0, -0.2 Z_t^(1), -0.2 Z_t^(2)],   ȳ_t = [y_t ; 0, 0],
    y_t = [2 sin^3(t/38.2), 2 cos^3(t/38.2)],

and wind ``Z_t ~ U(-45, 45)^2`` at the gust steps ``{20, 25, 32, 35, 40, 84, 133, 145, 158, 215}``,
``U(-2, 2)^2`` otherwise (the paper's values).

Compass convention: axis 1 is east, axis 2 is north. The wind force on the velocity is
``-0.2 Z_t``, so ``Z_t`` points to where the wind comes *from*: ``Z = (0, +45)`` is a wind
from the north that pushes the robot south. A gust's direction is the compass octant of ``Z_t``.

This module also holds the context generator: it turns each gust into text (direction,
strength, timing) with several paraphrase families, some held out of fine-tuning, and
distractor sentences.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..l2d.errors import InvalidArgumentError
from ..l2d.scenarios import ScenarioLibrary

__all__ = [
    "COMPASS",
    "GUST_STEPS",
    "ROBOT_TASK",
    "RobotContextGenerator",
    "RobotEpisode",
    "RobotTracking",
    "build_scenario_library",
    "compass_direction",
    "gust_strength",
]

GUST_STEPS: tuple[int, ...] = (20, 25, 32, 35, 40, 84, 133, 145, 158, 215)
COMPASS: tuple[str, ...] = ("east", "northeast", "north", "northwest", "west", "southwest", "south", "southeast")
CALM = "calm"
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
ROBOT_TASK = "Robot wind forecast: name the direction a gust hitting the robot at this step comes from, or calm"
_OPPOSITE = {
    "north": "south",
    "south": "north",
    "east": "west",
    "west": "east",
    "northeast": "southwest",
    "southwest": "northeast",
    "northwest": "southeast",
    "southeast": "northwest",
}
_ADJ = {
    "north": "northerly",
    "south": "southerly",
    "east": "easterly",
    "west": "westerly",
    "northeast": "north-easterly",
    "northwest": "north-westerly",
    "southeast": "south-easterly",
    "southwest": "south-westerly",
}


def compass_direction(z: NDArray[np.float64]) -> str:
    """Compass octant of the vector ``z = (east, north)`` (where the wind comes from)."""
    ang = float(np.degrees(np.arctan2(z[1], z[0]))) % 360.0
    return COMPASS[int(((ang + 22.5) % 360.0) // 45.0)]


def gust_strength(z: NDArray[np.float64]) -> str:
    """``"light"`` (|Z| < 20), ``"moderate"`` (< 40) or ``"strong"``."""
    mag = float(np.hypot(z[0], z[1]))
    return "light" if mag < 20 else ("moderate" if mag < 40 else "strong")


@dataclass(frozen=True)
class RobotEpisode:
    """One simulated episode.

    Attributes:
        wind: ``(T, 2)`` wind ``Z_t`` (east, north).
        w: ``(T, 4)`` disturbances ``w_t`` of the error dynamics.
        gusts: the gust steps of this episode.
        labels: ``(T,)`` the ground-truth scenario at each step (a direction at a gust step,
            ``"calm"`` otherwise).
    """

    wind: NDArray[np.float64]
    w: NDArray[np.float64]
    gusts: tuple[int, ...]
    labels: tuple[str, ...]


@dataclass(frozen=True)
class RobotTracking:
    """The robot-tracking plant of the paper (matrices above; ``T`` steps)."""

    T: int = 240
    period: float = 38.2
    amplitude: float = 2.0
    dt: float = 0.2
    gust_steps: tuple[int, ...] = GUST_STEPS
    gust_bound: float = 45.0
    noise_bound: float = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.T, int) or self.T < 1:
            raise InvalidArgumentError("T", f"must be a positive int, got {self.T!r}")

    @property
    def A(self) -> NDArray[np.float64]:
        d = self.dt
        return np.array([[1, 0, d, 0], [0, 1, 0, d], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)

    @property
    def B(self) -> NDArray[np.float64]:
        d = self.dt
        return np.array([[0, 0], [0, 0], [d, 0], [0, d]], dtype=np.float64)

    @property
    def Q(self) -> NDArray[np.float64]:
        return np.diag([1.0, 1.0, 0.0, 0.0])

    @property
    def R(self) -> NDArray[np.float64]:
        return np.diag([1e-2, 1e-2])

    def path(self, T: int | None = None) -> NDArray[np.float64]:
        """Astroid target ``y_t`` for ``t = 0..T`` (``(T+1, 2)``)."""
        t = np.arange((self.T if T is None else T) + 1, dtype=np.float64)
        s = t / self.period
        return np.stack([self.amplitude * np.sin(s) ** 3, self.amplitude * np.cos(s) ** 3], axis=1)

    def sample_wind(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """``(T, 2)`` wind: ``U(-45,45)^2`` at the gust steps, ``U(-2,2)^2`` otherwise."""
        z = rng.uniform(-self.noise_bound, self.noise_bound, size=(self.T, 2))
        for g in self.gust_steps:
            if g < self.T:
                z[g] = rng.uniform(-self.gust_bound, self.gust_bound, size=2)
        return z

    def disturbances(self, wind: NDArray[np.float64]) -> NDArray[np.float64]:
        """``w_t = A ȳ_t - ȳ_{t+1} + [0, 0, -0.2 Z_t]``, shape ``(T, 4)``."""
        wind = np.asarray(wind, dtype=np.float64)
        if wind.shape != (self.T, 2):
            raise InvalidArgumentError("wind", f"expected shape ({self.T}, 2), got {wind.shape}")
        y = self.path()
        ybar = np.concatenate([y, np.zeros_like(y)], axis=1)
        w = ybar[:-1] @ self.A.T - ybar[1:]
        w[:, 2:] += -self.dt * wind
        return w

    def episode(self, rng: np.random.Generator) -> RobotEpisode:
        """Sample one episode (wind, disturbances, ground-truth labels)."""
        wind = self.sample_wind(rng)
        gusts = tuple(g for g in self.gust_steps if g < self.T)
        labels = [CALM] * self.T
        for g in gusts:
            labels[g] = compass_direction(wind[g])
        return RobotEpisode(wind=wind, w=self.disturbances(wind), gusts=gusts, labels=tuple(labels))

    def x0(self) -> NDArray[np.float64]:
        """Initial state: on the path, at rest."""
        return np.zeros(4)

    def step(self, x: NDArray[np.float64], u: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        """One plant step ``x_{t+1} = A x_t + B u_t + w_t``: state ``(4,)``, input ``(2,)``, disturbance ``(4,)``."""
        return self.A @ x + self.B @ u + w

    def stage_cost(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> float:
        """Stage cost ``x'Qx + u'Ru`` of one step (the terminal cost ``x_T'Px_T`` is the controller's)."""
        return float(x @ self.Q @ x + u @ self.R @ u)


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


# ---------------------------------------------------------------------------------------------
# Context generator
# ---------------------------------------------------------------------------------------------
def _when(family: str, lead: int) -> str:
    if family == "radar":
        return "now" if lead == 0 else f"in {lead} step{'s' if lead > 1 else ''}"
    if family == "operator":
        return "right now" if lead == 0 else f"in {lead} step{'s' if lead > 1 else ''}"
    if family == "adjective":
        return "this step" if lead == 0 else f"{lead} step{'s' if lead > 1 else ''} from now"
    if family == "push":
        return "at this very step" if lead == 0 else f"after {lead} more step{'s' if lead > 1 else ''}"
    return "at the current step" if lead == 0 else f"expected in {lead} step{'s' if lead > 1 else ''}"


def _gust_sentence(family: str, direction: str, strength: str, lead: int) -> str:
    when = _when(family, lead)
    if family == "radar":
        return f"Weather radar: a {strength} gust from the {direction} arrives {when}."
    if family == "operator":
        return f"Heads up, {strength} wind from the {direction} hitting the robot {when}."
    if family == "adjective":
        return f"Expect a {strength} {_ADJ[direction]} gust {when}."
    if family == "push":  # held out: names where the wind pushes, not where it comes from
        return f"A {strength} blast will shove the robot toward the {_OPPOSITE[direction]} {when}."
    # "station", held out: formal phrasing
    return f"Anemometer report: {strength} gusting out of the {direction}, {when}."


_CALM_SENTENCES = {
    "radar": ("Weather radar: no gusts nearby.", "Weather radar: the air is calm."),
    "operator": ("All quiet, no wind hitting the robot.", "Heads up: nothing on the wind front."),
    "adjective": ("Expect still air.", "Expect a calm stretch without gusts."),
    "push": ("Nothing will shove the robot for a while.", "No blast is coming."),
    "station": ("Anemometer report: wind negligible.", "Anemometer report: calm conditions."),
}
_DISTRACTORS = (
    "The battery is at {pct}%.",
    "The operator is drinking coffee.",
    "A camera facing north was recalibrated yesterday.",
    "Someone mentioned a storm out west last week.",
    "The path is shaped like a star.",
    "Telemetry link quality is good.",
    "The east gate of the yard is closed.",
    "Lunch is at noon.",
)

TRAIN_FAMILIES: tuple[str, ...] = ("radar", "operator", "adjective")
HELD_OUT_FAMILIES: tuple[str, ...] = ("push", "station")


@dataclass(frozen=True)
class RobotContextGenerator:
    """Turn an episode's gusts into one context string per step.

    At step ``t`` the context announces the next gust ``g`` with ``0 <= g - t <= lead_steps``
    (its direction, strength and timing: "now" at ``t = g``, "in j steps" before), otherwise it
    is a calm sentence. With probability ``distractor_prob`` an irrelevant sentence is added
    before or after. The paraphrase family is drawn per gust from ``families``.
    """

    families: tuple[str, ...] = TRAIN_FAMILIES
    lead_steps: int = 1
    distractor_prob: float = 0.3

    def __post_init__(self) -> None:
        known = set(TRAIN_FAMILIES) | set(HELD_OUT_FAMILIES)
        bad = [f for f in self.families if f not in known]
        if not self.families or bad:
            raise InvalidArgumentError("families", f"unknown or empty families {bad}; known: {sorted(known)}")
        if not (0.0 <= self.distractor_prob <= 1.0):
            raise InvalidArgumentError("distractor_prob", f"must be in [0, 1], got {self.distractor_prob}")
        if self.lead_steps < 0:
            raise InvalidArgumentError("lead_steps", f"must be >= 0, got {self.lead_steps}")

    def gust_context(self, family: str, direction: str, strength: str, lead: int) -> str:
        """The sentence of one gust ``lead`` steps ahead (no distractor)."""
        return _gust_sentence(family, direction, strength, lead)

    def _distract(self, text: str, rng: np.random.Generator) -> str:
        if rng.random() < self.distractor_prob:
            d = _DISTRACTORS[int(rng.integers(len(_DISTRACTORS)))].format(pct=int(rng.integers(2, 10)) * 10)
            text = f"{d} {text}" if rng.random() < 0.5 else f"{text} {d}"
        return text

    def contexts(self, episode: RobotEpisode, rng: np.random.Generator) -> list[str]:
        """``T`` contexts for ``episode`` (deterministic given ``rng``).

        A calm report is drawn after each gust (and at the start) and then *held* until the next
        announcement, as a human operator's last message would be; so an episode has only a few
        dozen distinct contexts (about ``(lead_steps + 1)`` per gust plus one calm report per
        gap), which the L2D cache exploits.
        """
        T = len(episode.labels)
        fam_of = {g: self.families[int(rng.integers(len(self.families)))] for g in episode.gusts}
        out: list[str] = []
        calm_text: str | None = None
        for t in range(T):
            nxt = [g for g in episode.gusts if 0 <= g - t <= self.lead_steps]
            if nxt:
                g = nxt[0]
                z = episode.wind[g]
                out.append(
                    self._distract(_gust_sentence(fam_of[g], compass_direction(z), gust_strength(z), g - t), rng)
                )
                calm_text = None
            else:
                if calm_text is None:
                    fam = self.families[int(rng.integers(len(self.families)))]
                    options = _CALM_SENTENCES[fam]
                    calm_text = self._distract(options[int(rng.integers(len(options)))], rng)
                out.append(calm_text)
        return out


def few_shot_examples() -> list[tuple[str, str]]:
    """Fixed few-shot examples for the prompt (training families only; calm last, which biases
    an unsure model toward the harmless prediction ŵ ≈ 0)."""
    return [
        ("Weather radar: a strong gust from the west arrives in 2 steps.", "calm"),
        ("Weather radar: a strong gust from the west arrives now.", "west"),
        ("Expect a moderate southerly gust 1 step from now.", "calm"),
        ("Expect a moderate southerly gust this step.", "south"),
        ("Heads up, strong wind from the northeast hitting the robot right now.", "northeast"),
        ("Heads up, strong wind from the northeast hitting the robot in 3 steps.", "calm"),
        ("Weather radar: the air is calm.", "calm"),
    ]


@dataclass(frozen=True)
class LabelledContexts:
    """Evaluation contexts with their preferred scenario (by the distance rule)."""

    contexts: list[str] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)


def evaluation_set(
    env: RobotTracking,
    library: ScenarioLibrary,
    families: Sequence[str],
    episodes: int,
    seed: int,
    lead_steps: int = 2,
    calm_per_episode: int = 10,
) -> LabelledContexts:
    """Contexts of the gust-related steps (+ some calm steps) of fresh episodes, labelled with the
    scenario closest to the revealed window (the paper's distance rule)."""
    from ..finetune.pairs import scenario_distances

    rng = np.random.default_rng(seed)
    gen = RobotContextGenerator(families=tuple(families), lead_steps=lead_steps, distractor_prob=0.3)
    out = LabelledContexts()
    k = library.k
    for _ in range(episodes):
        ep = env.episode(rng)
        ctx = gen.contexts(ep, rng)
        near = {t for g in ep.gusts for t in range(max(0, g - lead_steps), g + 1)}
        calm = [t for t in range(env.T) if t not in near]
        chosen = sorted(near) + list(rng.choice(calm, size=min(calm_per_episode, len(calm)), replace=False))
        for t in chosen:
            h = min(k, env.T - t)
            d = scenario_distances(ep.w[t : t + h], library.trajectories)
            out.contexts.append(ctx[t])
            out.labels.append(library.names[int(np.argmin(d))])
    return out
