"""The closed loop (the paper's Algorithm 1) as a library object: :class:`InstructMPC`.

- :mod:`.instructmpc`: the loop (act / observe / end_episode, the controller call);
- :mod:`.forecasters`: context → forecast (the L2D modules, or an affine head);
- :mod:`.forecast`: what the controller receives;
- :mod:`.steps`: the step records and their windows;
- :mod:`.learner`: the :class:`Learner` protocol the loop drives;
- :mod:`.dpo_learner`: preference pairs and DPO rounds of the language model;
- :mod:`.head_learner`: the affine head's online step inside the loop;
- :mod:`.affine_head`: the provable learner (frozen LM features, ``ŵ = Θ φ(c)``, online steps);
- :mod:`.gate`: the trust gate (a learned λ ∈ [0, 1] on the forecast; λ = 0 is classic MPC);
- :mod:`.steps_rule`: the step sizes of the delayed projected step (paper, adaptive);
- :mod:`.rundir`: what is stored where, resume (:class:`RunDir`, :class:`MemoryRunDir`);
- :mod:`.resume`: an unfinished episode taken back to its start on reopening (no leak into its replay);
- :mod:`.training`: pair selection for a round, inline and background rounds.

:class:`JointL2D` (several L2D modules as one) lives in :mod:`instructmpc.l2d.joint`.
"""

from ..l2d.joint import JointL2D
from .affine_head import AffineHead, OgdSettings
from .dpo_learner import DpoLearner, DpoLearnerSettings
from .errors import LoopError, LoopInputError, LoopStateError, RunDirMismatchError, TrainingFailedWarning
from .forecast import Forecast
from .gate import TrustGate
from .head_learner import HeadLearner
from .instructmpc import InstructMPC, ScenarioController
from .learner import Learner
from .rundir import MemoryRunDir, RunDir
from .training import select_pairs

__all__ = [
    "AffineHead",
    "DpoLearner",
    "DpoLearnerSettings",
    "Forecast",
    "HeadLearner",
    "InstructMPC",
    "JointL2D",
    "Learner",
    "LoopError",
    "LoopInputError",
    "LoopStateError",
    "MemoryRunDir",
    "OgdSettings",
    "RunDir",
    "RunDirMismatchError",
    "ScenarioController",
    "TrainingFailedWarning",
    "TrustGate",
    "select_pairs",
]
