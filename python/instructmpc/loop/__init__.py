"""The closed loop (the paper's Algorithm 1) as a library object: :class:`InstructMPC`.

- :mod:`.instructmpc`: the loop (act / observe / end_episode, pairs, rounds);
- :mod:`.forecast`: what the controller receives;
- :mod:`.joint`: several L2D modules as one (product of scenario sets);
- :mod:`.affine_head`: the provable learner (frozen LM features, ``ŵ = Θ φ(c)``, online steps);
- :mod:`.rundir`: what is stored where, resume;
- :mod:`.training`: pair selection for a round, inline and background rounds.
"""

from ..l2d.joint import JointL2D
from .affine_head import AffineHead, OgdSettings
from .errors import LoopError, LoopInputError, LoopStateError, RunDirMismatchError, TrainingFailedWarning
from .forecast import Forecast
from .instructmpc import InstructMPC, ScenarioController
from .rundir import RunDir
from .training import select_pairs

__all__ = [
    "AffineHead",
    "Forecast",
    "InstructMPC",
    "JointL2D",
    "LoopError",
    "LoopInputError",
    "LoopStateError",
    "OgdSettings",
    "RunDir",
    "RunDirMismatchError",
    "ScenarioController",
    "TrainingFailedWarning",
    "select_pairs",
]
