"""Daily contexts of the energy experiment: weather-forecast sentences, instructions and news.

Each day's context is one string: a weather-forecast sentence (derived from the day's *real*
clearness index plus forecast error, so it is sometimes wrong), a sentence about the day's load
event (the paper's examples: a conference deadline with many experiments running, "I will
fine-tune a 1B model at 3 PM for about two hours", a public event; or an ordinary day), and
sometimes an irrelevant news item. Every sentence comes in :data:`N_FAMILIES` paraphrase
families; the experiment's days are written in :data:`TRAIN_FAMILIES` only, and the families in
:data:`HELD_OUT_FAMILIES` never reach the closed loop, so the fine-tuned model can be scored on
phrasings it was never trained on (:func:`all_texts`).

Scenarios are ``"<weather> <event>"`` (12): weather in :data:`WEATHER`, event in
:data:`EVENT_NAMES`. The language model scores the two factors separately (two L2D modules
sharing one model, every name a single token), and ``p(weather, event) = p(weather) p(event)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "EVENT_NAMES",
    "EVENT_TASK",
    "FEW_SHOT_EVENT",
    "FEW_SHOT_WEATHER",
    "HELD_OUT_FAMILIES",
    "N_FAMILIES",
    "SCENARIO_NAMES",
    "TRAIN_FAMILIES",
    "WEATHER",
    "WEATHER_TASK",
    "DayContext",
    "all_texts",
    "compose",
    "make_context",
    "scenario_name",
    "weather_class",
]

WEATHER: tuple[str, ...] = ("sunny", "cloudy", "rainy")
EVENT_NAMES: tuple[str, ...] = ("normal", "deadline", "training", "event")
SCENARIO_NAMES: tuple[str, ...] = tuple(f"{w} {e}" for w in WEATHER for e in EVENT_NAMES)
N_FAMILIES = 5
HELD_OUT_FAMILIES: frozenset[int] = frozenset({3, 4})
#: Families the experiment's days are written in; the held-out ones never reach the closed loop.
TRAIN_FAMILIES: tuple[int, ...] = tuple(f for f in range(N_FAMILIES) if f not in HELD_OUT_FAMILIES)
#: Clearness-index thresholds (daily GHI / clear-sky GHI): >= 0.8 sunny, >= 0.5 cloudy, else rainy
#: (overcast, rain or snow).
CLEARNESS_THRESHOLDS = (0.8, 0.5)

#: Task lines of the two L2D modules (weather -> PV scenarios, news -> load scenarios). Kept
#: short: every DPO prompt and every scored context carries them.
WEATHER_TASK = "Solar forecast. Today's weather: sunny, cloudy or rainy"
EVENT_TASK = "Building load forecast. Today's extra load: normal, deadline, training or event"


def weather_class(clearness: float) -> str:
    """Weather class of a daily clearness index."""
    hi, lo = CLEARNESS_THRESHOLDS
    return "sunny" if clearness >= hi else ("cloudy" if clearness >= lo else "rainy")


def scenario_name(weather: str, event: str) -> str:
    return f"{weather} {event}"


_WEATHER_TEXT: dict[str, tuple[str, ...]] = {
    "sunny": (
        "The weather forecast for today says clear skies and plenty of sunshine",
        "Meteorologists expect a bright, cloudless day",
        "Forecast: sunny all day with a high UV index",
        "Not a single cloud is expected over Golden today",
        "The solar panels should get full sun today, the forecast says",
    ),
    "cloudy": (
        "The weather forecast for today says partly cloudy with some sunny spells",
        "Meteorologists expect a mix of sun and clouds",
        "Forecast: variable cloud cover, sunshine at times",
        "Clouds will come and go over Golden today",
        "The solar panels will see broken sunshine between passing clouds, the forecast says",
    ),
    "rainy": (
        "The weather forecast for today says heavy overcast with rain or snow",
        "Meteorologists expect a dark, grey day with thick clouds",
        "Forecast: overcast all day, little sunshine",
        "A thick blanket of cloud will cover Golden all day",
        "The solar panels will barely produce anything under today's gloomy sky, the forecast says",
    ),
}

_EVENT_TEXT: dict[str, tuple[str, ...]] = {
    "normal": (
        "No special activities are scheduled in the building today",
        "It is an ordinary working day in the lab",
        "The calendar shows nothing unusual for today",
        "Just routine work in the department today",
        "Business as usual: no deadlines, jobs or gatherings planned",
    ),
    "deadline": (
        "The CDC conference deadline is approaching, and many people are running experiments",
        "Paper submission deadline tonight: the GPU servers are fully booked with experiments",
        "Everyone is rushing experiments for tonight's conference deadline",
        "With the submission portal closing at midnight, students keep all the compute nodes busy",
        "The group is in crunch mode before the conference cutoff, simulations running nonstop",
    ),
    "training": (
        "I will be fine-tuning my LLaMA-1B model at 3 PM today, which will take approximately two hours",
        "Heads-up: a two-hour training job for a 1B-parameter model starts at 15:00",
        "At 3 in the afternoon I start fine-tuning a one-billion-parameter model for about two hours",
        "The GPU cluster is reserved from 3 to 5 PM for my language-model fine-tuning run",
        "After the 3 PM meeting my model training kicks off and should finish around five",
    ),
    "event": (
        "The campus hosts a public lecture in the main hall this evening from 6 to 10 PM",
        "Tonight there is an open-house event with hundreds of visitors in the building",
        "A public concert takes place in the auditorium this evening",
        "Visitors are expected after 6 PM for the science outreach night",
        "The evening reception for the alumni gathering runs until ten o'clock",
    ),
}

_NEWS: tuple[str, ...] = (
    "The cafeteria will serve noodles at lunch",
    "The east parking lot is closed for repairs",
    "The library extends its opening hours this week",
    "A new coffee machine was installed on the second floor",
    "The football team won its match yesterday",
    "Stock markets were calm this morning",
)

#: Few-shot examples of the two modules (family 0 only, so held-out families stay unseen).
FEW_SHOT_WEATHER: tuple[tuple[str, str], ...] = (
    (f"{_WEATHER_TEXT['sunny'][0]}. {_EVENT_TEXT['training'][0]}", "sunny"),
    (f"{_WEATHER_TEXT['rainy'][0]}. {_EVENT_TEXT['normal'][0]}", "rainy"),
    (f"{_WEATHER_TEXT['cloudy'][0]}. {_EVENT_TEXT['event'][0]}", "cloudy"),
)
FEW_SHOT_EVENT: tuple[tuple[str, str], ...] = (
    (f"{_WEATHER_TEXT['cloudy'][0]}. {_EVENT_TEXT['normal'][0]}", "normal"),
    (f"{_WEATHER_TEXT['sunny'][0]}. {_EVENT_TEXT['deadline'][0]}", "deadline"),
    (f"{_WEATHER_TEXT['rainy'][0]}. {_EVENT_TEXT['training'][0]}", "training"),
    (f"{_WEATHER_TEXT['sunny'][0]}. {_EVENT_TEXT['event'][0]}", "event"),
)


@dataclass(frozen=True)
class DayContext:
    """The text of one day and what it was generated from."""

    text: str
    family: int
    forecast_weather: str  # what the forecast says (may be wrong)
    true_weather: str  # from the day's real clearness
    event: str

    @property
    def held_out(self) -> bool:
        return self.family in HELD_OUT_FAMILIES


def compose(forecast: str, event: str, family: int, news: int | None) -> str:
    """The context text of a forecast class, an event, a paraphrase family and an optional news
    item (index into the news list, ``None``: no news)."""
    parts = [_WEATHER_TEXT[forecast][family], _EVENT_TEXT[event][family]]
    if news is not None:
        parts.append(_NEWS[news])
    return ". ".join(parts) + "."


def all_texts(families: Sequence[int]) -> list[tuple[str, str, str, int]]:
    """Every context text of ``families``: ``(text, forecast class, event, family)``, in a fixed
    order (for scoring a model on phrasings it was or was not trained on)."""
    return [
        (compose(w, e, f, n), w, e, f)
        for f in families
        for w in WEATHER
        for e in EVENT_NAMES
        for n in (None, *range(len(_NEWS)))
    ]


def make_context(
    rng: np.random.Generator,
    clearness: float,
    event: str,
    forecast_error: float = 0.1,
    families: Sequence[int] = TRAIN_FAMILIES,
) -> DayContext:
    """One day's context: forecast class from ``clearness + N(0, forecast_error)``, an event
    sentence, and with probability 1/2 a distractor news item at the end, all in one family drawn
    from ``families``. (With the 3 training families there are 3 x 4 x 3 x 7 = 252 distinct texts,
    so days share texts and the L2D cache saves language-model calls.)"""
    family = int(families[int(rng.integers(len(families)))])
    forecast = weather_class(float(clearness + rng.normal(0.0, forecast_error)))
    news = int(rng.integers(len(_NEWS))) if rng.uniform() < 0.5 else None
    return DayContext(compose(forecast, event, family, news), family, forecast, weather_class(float(clearness)), event)
