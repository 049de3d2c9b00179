"""The paper's Application 2, building energy management, on the closed loop ``im.InstructMPC``.

Modules, by job:

- :mod:`.config`: :class:`EnergyConfig`, the method rows;
- :mod:`.contexts`: the daily context sentences, their paraphrase families, the tasks and the
  scenario names;
- :mod:`.data`: the record, loads, contexts, chronological scenarios (:class:`ChronoScenarios`);
- :mod:`.controllers`: the battery controllers the loop drives (certainty-equivalent and
  scenario-weighted);
- :mod:`.simulate`: one day on the plant;
- :mod:`.runner`: the rows without a language model, the references, the two language-model passes;
- :mod:`.interference`: how DPO on one module moves the other;
- :mod:`.report`: tables and plots; :mod:`.cli`: ``instructmpc energy``.
"""

from __future__ import annotations

from .cli import OUTPUTS, OutputDirError, register, run_experiment
from .config import METHODS, EnergyConfig
from .controllers import CertaintyEquivalentBattery, ScenarioBattery, make_mpc
from .data import ChronoScenarios, EnergyData, build_data
from .runner import Experiment
from .simulate import DayResult, simulate_day

__all__ = [
    "METHODS",
    "OUTPUTS",
    "CertaintyEquivalentBattery",
    "ChronoScenarios",
    "DayResult",
    "EnergyConfig",
    "EnergyData",
    "Experiment",
    "OutputDirError",
    "ScenarioBattery",
    "build_data",
    "make_mpc",
    "register",
    "run_experiment",
    "simulate_day",
]
