"""One sentence per scenario for the channel reader, where the scenario sets have none.

The robot's direction module reads with its library's own descriptions
(:func:`~instructmpc.experiments.robot.scenarios.build_factored_scenarios` gives
``"no gust this step or the next"``, ``"a gust from the north"``, ...). Its timing and strength
modules, and the energy experiment's weather and event modules, are built from plain
trajectory dicts without descriptions; these are theirs, worded like the task lines
(:data:`~instructmpc.experiments.robot.texts.TIMING_TASK`, ...). They were written once and not
tuned on the benchmark's contexts.
"""

from __future__ import annotations

__all__ = ["EVENT_DESCRIPTIONS", "STRENGTH_DESCRIPTIONS", "TIMING_DESCRIPTIONS", "WEATHER_DESCRIPTIONS"]

TIMING_DESCRIPTIONS: dict[str, str] = {
    "now": "the gust hits the robot now, at this step",
    "next": "the gust hits the robot next, one step later",
}
STRENGTH_DESCRIPTIONS: dict[str, str] = {
    "light": "a light gust",
    "moderate": "a moderate gust",
    "strong": "a strong gust",
}
WEATHER_DESCRIPTIONS: dict[str, str] = {
    "sunny": "a clear, sunny day with full sunshine",
    "cloudy": "a partly cloudy day, sun and clouds in turn",
    "rainy": "an overcast day with rain and thick clouds",
}
EVENT_DESCRIPTIONS: dict[str, str] = {
    "normal": "an ordinary day with no extra load",
    "deadline": "a conference deadline, many experiments running",
    "training": "a language-model training job in the afternoon",
    "event": "a public event in the building in the evening",
}
