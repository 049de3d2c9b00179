"""The robot application in one namespace: the plant (:mod:`instructmpc.envs.robot`), its texts
(:mod:`.texts`) and its scenarios (:mod:`.scenarios`), for callers that use all three as
``R.<name>`` (the experiment runner, the console, the model server's bench, benches, tests).

Nothing is defined here; each name lives in the module its job belongs to.
"""

from __future__ import annotations

from ...envs.robot import CALM, COMPASS, GUST_STEPS, RobotEpisode, RobotTracking, compass_direction
from .scenarios import (
    SCENARIO_NAMES,
    STRENGTHS,
    TIMINGS,
    FactoredScenarios,
    build_factored_scenarios,
    build_scenario_library,
    factored_labels,
    gust_strength,
    windows,
)
from .texts import (
    _ADJ as _ADJ,  # the adjective of each direction, which test_robot checks the sentences against
)
from .texts import (
    DIRECTION_TASK,
    HELD_OUT_FAMILIES,
    ROBOT_TASK,
    STRENGTH_TASK,
    TIMING_TASK,
    TRAIN_FAMILIES,
    LabelledContexts,
    RobotContextGenerator,
    evaluation_set,
    few_shot_examples,
)

__all__ = [
    "CALM",
    "COMPASS",
    "DIRECTION_TASK",
    "GUST_STEPS",
    "HELD_OUT_FAMILIES",
    "ROBOT_TASK",
    "SCENARIO_NAMES",
    "STRENGTHS",
    "STRENGTH_TASK",
    "TIMINGS",
    "TIMING_TASK",
    "TRAIN_FAMILIES",
    "FactoredScenarios",
    "LabelledContexts",
    "RobotContextGenerator",
    "RobotEpisode",
    "RobotTracking",
    "build_factored_scenarios",
    "build_scenario_library",
    "compass_direction",
    "evaluation_set",
    "factored_labels",
    "few_shot_examples",
    "gust_strength",
    "windows",
]
