"""``instructmpc robustness``: what bad text costs the zero-shot loop, with and without the trust gate.

For the robot and the energy application, eight text cases built from each application's own
context stream (:mod:`.cases`: good, uninformative, contradictory, wrong, hostile, empty, long,
foreign); per case classic MPC, the un-gated and the gated zero-shot loop (no DPO rounds) over a
warm-up and an evaluation part (:mod:`.robot_run`, :mod:`.energy_run`, :mod:`.runner`); the
outputs (:mod:`.report`) and the command line (:mod:`.cli`). Write-up: ``docs/results-robustness.md``.
"""

from .cases import BAD_CASES, CASES
from .cli import register
from .config import APPS, RobustnessConfig
from .result import METHODS, CaseResult
from .runner import run_robustness

__all__ = ["APPS", "BAD_CASES", "CASES", "METHODS", "CaseResult", "RobustnessConfig", "register", "run_robustness"]
