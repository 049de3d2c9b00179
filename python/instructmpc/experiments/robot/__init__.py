"""``instructmpc robot``: the paper's Application 1 (robot tracking under wind gusts), built on
:class:`instructmpc.InstructMPC`.

- :mod:`.texts`: the task lines, the context generator, few-shot examples;
- :mod:`.scenarios`: the scenario sets (the paper's direction-only one, the factored one);
- :mod:`.application`: the plant, texts and scenarios as one namespace;
- :mod:`.config`: the experiment's settings;
- :mod:`.runner`: the methods on the seeded episodes, resume;
- :mod:`.report`: CSV tables and plots;
- :mod:`.live`: contexts typed on stdin;
- :mod:`.cli`: the command line.
"""

from .cli import register
from .config import RobotExperimentConfig
from .live import run_live
from .runner import HEADS, METHODS, CrashForTest, EpisodeResult, RobotExperiment

__all__ = [
    "HEADS",
    "METHODS",
    "CrashForTest",
    "EpisodeResult",
    "RobotExperiment",
    "RobotExperimentConfig",
    "register",
    "run_live",
]
