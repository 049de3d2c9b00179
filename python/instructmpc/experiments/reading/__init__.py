"""``instructmpc reading``: how well each reader reads held-out paraphrases (``docs/results-reading.md``).

- :mod:`.families`: the held-out paraphrase families, written for the benchmark;
- :mod:`.descriptions`: the channel reader's scenario sentences the scenario sets lack;
- :mod:`.benchmarks`: each application's modules, labelled contexts and joint distribution;
- :mod:`.runner`: the readers, the committed runs' rounds, :func:`run`;
- :mod:`.report`: CSV rows, per-family accuracies and the plot;
- :mod:`.cli`: the command line.
"""

from __future__ import annotations

from .benchmarks import APPS, AppBenchmark, ReadingModule, app_benchmark
from .cli import register
from .families import EnergyContext, RobotContext, energy_contexts, robot_contexts
from .runner import BASE_READERS, BUNDLED, ReadingConfig, model_label, run

__all__ = [
    "APPS",
    "BASE_READERS",
    "BUNDLED",
    "AppBenchmark",
    "EnergyContext",
    "ReadingConfig",
    "ReadingModule",
    "RobotContext",
    "app_benchmark",
    "energy_contexts",
    "model_label",
    "register",
    "robot_contexts",
    "run",
]
