"""Held-out paraphrase families of the reading benchmark, written for it.

None of these sentences comes from the experiments' generators (the robot's
:mod:`~instructmpc.experiments.robot.texts`, the energy's
:mod:`~instructmpc.experiments.energy.contexts`): they are new phrasings, so a reader fine-tuned
on the generators' texts is scored on texts it never saw.

Robot (:func:`robot_contexts`, 224 contexts). A gust context announces a gust that hits the arm
now or at the next step, labelled ``(direction it comes from, "now" | "next", strength)`` as
:func:`~instructmpc.experiments.robot.scenarios.factored_labels` labels steps. Six gust families
(:data:`ROBOT_GUST_FAMILIES`): ``lidar`` and ``crew`` (plain wordings), ``abbrev`` (``"NW gust"``),
``push`` (where the gust pushes the arm: a gust *from* the west pushes it *toward the east*),
``synonym`` (``gentle``/``medium``/``violent`` for the strengths) and ``bulletin`` (the direction
as a wind name, ``"a westerly"``). A calm context must read as ``calm``: ``negation`` ("no gust from
the west"), ``too_far`` (a gust two or more steps away: the direction module looks one step
ahead), ``elsewhere`` (a gust that hits something else), ``past`` (a gust that is over) and
``still`` (plain calm reports).

Energy (:func:`energy_contexts`, 224 contexts): a day's weather sentence and load sentence, in
either order, labelled ``(weather, event)`` with the names of
:mod:`~instructmpc.experiments.energy.contexts`. Weather sentences include negations ("not a
cloud", "the sun will not come out") and reports of elsewhere or later; load sentences include
a cancelled deadline, an event next week and one on another campus, all labelled ``normal``, and
abbreviations (``"Wx: OVC, RA"``, ``"FT job, 1B params, 3pm-5pm"``).
"""

from __future__ import annotations

from dataclasses import dataclass

from ...envs.robot import CALM, COMPASS
from ..energy.contexts import EVENT_NAMES, WEATHER
from ..robot.scenarios import STRENGTHS, TIMINGS

__all__ = [
    "ENERGY_FAMILIES",
    "ROBOT_CALM_FAMILIES",
    "ROBOT_GUST_FAMILIES",
    "EnergyContext",
    "RobotContext",
    "energy_contexts",
    "robot_contexts",
]

ROBOT_GUST_FAMILIES: tuple[str, ...] = ("lidar", "crew", "abbrev", "push", "synonym", "bulletin")
ROBOT_CALM_FAMILIES: tuple[str, ...] = ("negation", "too_far", "elsewhere", "past", "still")
ENERGY_FAMILIES: tuple[str, ...] = ("plain", "abbrev", "negation", "elsewhere")

_ABBR = {
    "north": "N",
    "northeast": "NE",
    "east": "E",
    "southeast": "SE",
    "south": "S",
    "southwest": "SW",
    "west": "W",
    "northwest": "NW",
}
# where a gust from each direction pushes the arm (the wind blows from `d` toward its opposite)
_TOWARD = {
    "north": "south",
    "northeast": "southwest",
    "east": "west",
    "southeast": "northwest",
    "south": "north",
    "southwest": "northeast",
    "west": "east",
    "northwest": "southeast",
}
_WIND_NAME = {
    "north": "a northerly",
    "northeast": "a northeasterly",
    "east": "an easterly",
    "southeast": "a southeasterly",
    "south": "a southerly",
    "southwest": "a southwesterly",
    "west": "a westerly",
    "northwest": "a northwesterly",
}
_SYNONYM = {"light": "gentle", "moderate": "medium-force", "strong": "violent"}
_NOW = ("this instant", "immediately", "at this very moment")
_NEXT = ("on the following step", "one step later", "a single step from now")


def _when(timing: str, variant: int) -> str:
    return (_NOW if timing == "now" else _NEXT)[variant % 3]


def _gust_text(family: str, direction: str, timing: str, strength: str, variant: int) -> str:
    when = _when(timing, variant)
    if family == "lidar":
        return f"Lidar sees a {strength} gust out of the {direction} reaching the arm {when}."
    if family == "crew":
        return f"Crew note: {strength} winds blowing in from the {direction} will strike {when}."
    if family == "abbrev":
        return f"WIND ALERT {_ABBR[direction]} gust, {strength}, {when}."
    if family == "push":
        return f"A {strength} gust pushes the arm toward the {_TOWARD[direction]} {when}."
    if family == "synonym":
        return f"The mast registers a {_SYNONYM[strength]} gust coming from the {direction}, hitting {when}."
    # bulletin
    return f"Site bulletin: {_WIND_NAME[direction]} of {strength} force reaches the robot {when}."


def _calm_text(family: str, direction: str, strength: str, variant: int) -> str:
    v = variant % 2
    if family == "negation":
        return (
            f"No gust from the {direction} is expected at all.",
            f"Lidar: nothing {strength} out of the {direction}, the sector is quiet.",
        )[v]
    if family == "too_far":
        steps = 3 + variant % 4
        return (
            f"A {strength} gust from the {direction} is due in {steps} steps, not sooner.",
            f"WIND ALERT {_ABBR[direction]} gust, {strength}, ETA {steps} steps.",
        )[v]
    if family == "elsewhere":
        return (
            f"A {strength} gust from the {direction} is hitting the neighbouring yard, not the robot.",
            f"The weather station across town reports {strength} gusts out of the {direction}.",
        )[v]
    if family == "past":
        return (
            f"The {strength} gust from the {direction} has already passed.",
            f"Earlier today {_WIND_NAME[direction]} blew through; the air has settled since.",
        )[v]
    # still: the direction word is a distractor here
    return (
        f"Lidar: still air around the arm, the {direction} sensor reads zero.",
        f"Crew note: dead calm on site; the vane points {direction} but nothing moves.",
    )[v]


@dataclass(frozen=True)
class RobotContext:
    """One labelled robot context: ``direction`` is ``calm`` for a calm context, whose
    ``timing`` and ``strength`` are then ``None`` (nothing to read)."""

    text: str
    family: str
    direction: str
    timing: str | None
    strength: str | None

    @property
    def calm(self) -> bool:
        return self.direction == CALM


@dataclass(frozen=True)
class EnergyContext:
    """One labelled energy day: the weather its forecast states and its load event."""

    text: str
    family: str
    weather: str
    event: str


def robot_contexts() -> list[RobotContext]:
    """The 224 robot contexts: 144 gust contexts (each of the 48 direction × timing × strength
    combinations three times, in three different families) and 80 calm ones (each calm family
    and variant with every direction; strengths cycle), in a fixed order."""
    combos = [(d, t, s) for d in COMPASS for t in TIMINGS for s in STRENGTHS]
    out: list[RobotContext] = []
    for rep in range(3):
        for i, (d, t, s) in enumerate(combos):
            fam = ROBOT_GUST_FAMILIES[(i + 2 * rep) % len(ROBOT_GUST_FAMILIES)]
            out.append(RobotContext(_gust_text(fam, d, t, s, i + rep), fam, d, t, s))
    n = 0
    for fam in ROBOT_CALM_FAMILIES:
        for v in range(2):
            for d in COMPASS:
                text = _calm_text(fam, d, STRENGTHS[n % 3], v + 2 * (n % 2))
                out.append(RobotContext(text, fam, CALM, None, None))
                n += 1
    return out


_WEATHER_SENTENCES: dict[str, tuple[tuple[str, str], ...]] = {
    "sunny": (
        ("plain", "Outlook for the site: blue sky from dawn to dusk"),
        ("plain", "A high-pressure ridge keeps the sky clear all day"),
        ("abbrev", "Wx: SKC, strong sunshine, UV 8"),
        ("negation", "Not a cloud in sight for the whole day"),
        ("negation", "No rain and no overcast expected, just sunshine"),
        ("elsewhere", "Storms stay over the mountains; here the sun shines all day"),
        ("elsewhere", "Rain is due next week, but today is bright and clear"),
        ("plain", "The roof array will bask in unbroken sun today"),
    ),
    "cloudy": (
        ("plain", "Outlook for the site: sun and cloud taking turns"),
        ("plain", "Scattered clouds drift by, with bright intervals in between"),
        ("abbrev", "Wx: SCT/BKN clouds, sunny breaks"),
        ("negation", "Neither fully sunny nor fully overcast today, clouds on and off"),
        ("negation", "No steady sunshine today, but no heavy rain either, just patchy cloud"),
        ("elsewhere", "Yesterday was grey; today brings a mix of clouds and sun"),
        ("elsewhere", "The coast gets full sun, while here partial clouds come and go"),
        ("plain", "The roof array will see sunshine interrupted by passing clouds"),
    ),
    "rainy": (
        ("plain", "Outlook for the site: solid grey overcast and steady rain"),
        ("plain", "A low-pressure system brings drizzle and thick cloud all day"),
        ("abbrev", "Wx: OVC, RA, visibility poor"),
        ("negation", "The sun will not come out at all today"),
        ("negation", "No sunshine expected, only dense clouds and showers"),
        ("elsewhere", "Other towns stay dry, but a downpour sits over the site all day"),
        ("elsewhere", "Last week was sunny; today is a wet, dark, overcast day"),
        ("plain", "The roof array will produce next to nothing under heavy rain clouds"),
    ),
}

_EVENT_SENTENCES: dict[str, tuple[tuple[str, str], ...]] = {
    "normal": (
        ("plain", "The building runs its usual weekday routine"),
        ("plain", "Nothing out of the ordinary is on the agenda"),
        ("plain", "Only the regular office loads are planned"),
        ("plain", "A quiet day: people work at their desks as always"),
        ("negation", "The paper deadline was postponed to next month, so nobody is rushing"),
        ("negation", "My fine-tuning run is cancelled; no big jobs will start today"),
        ("negation", "There is no concert or reception here tonight"),
        ("elsewhere", "The open house takes place at the other campus, not in our building"),
        ("elsewhere", "The big public lecture is next week; today is ordinary"),
        ("elsewhere", "Our neighbours' lab submits to a conference tonight; our group has nothing due"),
    ),
    "deadline": (
        ("plain", "Submission day: every workstation is crunching simulations until midnight"),
        ("plain", "The journal revision is due tonight and all servers run experiments"),
        ("abbrev", "Conf. deadline 23:59 AoE, compute queue completely full"),
        ("plain", "Students race to finish their experiments before tonight's submission cutoff"),
        ("negation", "The deadline was not moved: it is still tonight, and the cluster is packed"),
        ("plain", "Final push before the workshop deadline, benchmarks running all day"),
    ),
    "training": (
        ("plain", "A 1B-parameter LLM training job occupies the GPUs from 3 to 5 PM"),
        ("plain", "From 15:00 on, the lab fine-tunes a one-billion-parameter model for two hours"),
        ("abbrev", "FT job, 1B params, 3pm-5pm, all GPUs"),
        ("plain", "This afternoon at three my language model starts its two-hour fine-tuning"),
        ("negation", "The fine-tuning run was not cancelled: it starts at 3 PM for two hours"),
        ("plain", "The GPUs will train a billion-parameter network between 3 and 5 in the afternoon"),
    ),
    "event": (
        ("plain", "An evening gala with hundreds of guests fills the atrium from 6 PM"),
        ("plain", "Tonight the building hosts a public science fair until 10"),
        ("abbrev", "Evt: open house 18:00-22:00, main hall"),
        ("plain", "A crowd is expected this evening for the public talk in the lecture hall"),
        ("negation", "The reception was not called off: guests arrive after six tonight"),
        ("plain", "The auditorium holds a community concert this evening"),
    ),
}


def energy_contexts() -> list[EnergyContext]:
    """The 224 energy days: each of the 28 load sentences with 8 weather sentences (classes
    cycling), the load sentence first on every other day; a day's family is its load sentence's
    unless that one is ``plain`` (then the weather sentence's)."""
    weather = [(w, *_WEATHER_SENTENCES[w][i]) for i in range(8) for w in WEATHER]  # interleaved classes
    events = [(e, fam, text) for e in EVENT_NAMES for fam, text in _EVENT_SENTENCES[e]]
    out: list[EnergyContext] = []
    for j, (event, efam, etext) in enumerate(events):
        for i in range(8):
            w, wfam, wtext = weather[(j + 5 * i) % len(weather)]  # 5 is prime to 24: 8 distinct
            text = f"{etext}. {wtext}." if (i + j) % 2 else f"{wtext}. {etext}."
            out.append(EnergyContext(text, efam if efam != "plain" else wfam, w, event))
    return out
