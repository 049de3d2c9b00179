"""The robot's texts: the task lines, the context generator (each gust as a sentence of one of
several paraphrase families, some held out of fine-tuning, plus distractor sentences), the
few-shot examples, and labelled evaluation contexts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ...envs.robot import RobotEpisode, RobotTracking, compass_direction
from ...errors import InvalidArgumentError, check_int, check_real
from ...l2d.scenarios import ScenarioLibrary, scenario_distances
from .scenarios import gust_strength

__all__ = [
    "DIRECTION_TASK",
    "HELD_OUT_FAMILIES",
    "ROBOT_TASK",
    "STRENGTH_TASK",
    "TIMING_TASK",
    "TRAIN_FAMILIES",
    "LabelledContexts",
    "RobotContextGenerator",
    "evaluation_set",
    "few_shot_examples",
]

#: Task line of the paper's direction-only scenario set.
ROBOT_TASK = "Robot wind forecast: name the direction a gust hitting the robot at this step comes from, or calm"
#: Task lines of the factored set's three L2D modules (direction, timing, strength).
DIRECTION_TASK = (
    "Robot wind forecast: name the direction a gust announced for this step or the next one comes from, or calm"
)
TIMING_TASK = "Robot wind forecast: does the announced gust hit the robot now, at this step, or next, one step later"
STRENGTH_TASK = "Robot wind forecast: how strong is the announced gust: light, moderate or strong"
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
        check_real("distractor_prob", self.distractor_prob, minimum=0.0, maximum=1.0)
        check_int("lead_steps", self.lead_steps, minimum=0)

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
