"""The robot cases: the robot experiment's episodes and texts, its calibrated factored reader,
classic MPC, and the zero-shot loop without and with the trust gate."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from typing import Any

from ...loop import InstructMPC, TrustGate
from ..robot.config import RobotExperimentConfig
from ..robot.runner import RobotExperiment
from .cases import robot_texts
from .config import RobustnessConfig
from .result import CaseResult

__all__ = ["robot_experiment", "run_robot"]


def robot_experiment(cfg: RobustnessConfig) -> RobotExperiment:
    """The robot experiment whose episodes, texts, plant and reader the cases use (its default
    settings but ``T``, the seed, the model and the episode counts; nothing is written)."""
    rcfg = RobotExperimentConfig(
        episodes=cfg.robot_eval,
        seed=cfg.seed,
        T=cfg.robot_T,
        max_warmup_episodes=cfg.robot_warmup,
        model=cfg.model,
    )
    with tempfile.TemporaryDirectory() as tmp:  # the experiment makes its run directory; unused here
        return RobotExperiment(rcfg, tmp, progress=False, log=lambda _: None)


def run_robot(
    cfg: RobustnessConfig, backend: Any, log: Callable[[str], None] = lambda _: None
) -> tuple[list[CaseResult], dict[str, Any]]:
    """Every case of ``cfg`` on the robot; returns the results and facts of the run.

    The un-gated loop has nothing to learn (``learning=False``, no gate), so it runs the evaluation
    episodes only; the gated loop runs the warm-up episodes first and carries λ into the
    evaluation. Both share one reader (its cache: each distinct text is scored once).

    Args:
        cfg: sizes, cases, λ_0.
        backend: the scoring backend (the bundled model, or what ``cfg.model`` names).
    """
    exp = robot_experiment(cfg)
    T, lead = cfg.robot_T, exp.config.lead_steps
    t0 = time.perf_counter()
    l2d = exp.make_l2d(calibrated=True, backend=backend)
    warm = [exp.episode(e, warmup=True) for e in range(cfg.robot_warmup)]
    evals = [exp.episode(e) for e in range(cfg.robot_eval)]
    classic = [exp.model_free("classic", ep).cost for ep, _ in evals]
    out = []
    for case in cfg.cases:
        tc = time.perf_counter()
        res = CaseResult("robot", case, {"classic": list(classic)})
        gate = TrustGate(cfg.lam0, step="adaptive")
        gated = InstructMPC(exp.mpc, l2d, None, learning=False, gate=gate, episode_length=T)
        ungated = InstructMPC(exp.mpc, l2d, None, learning=False, episode_length=T)
        texts: set[str] = set()
        for ep, ctx in warm:
            c = robot_texts(case, ep, ctx, lead)
            texts.update(c)
            res.gated_warmup.append(exp.run_episode(gated, ep, c).cost)
        res.lam_after_warmup = float(gate.lam[0])
        res.costs["ungated"], res.costs["gated"] = [], []
        for ep, ctx in evals:
            c = robot_texts(case, ep, ctx, lead)
            texts.update(c)
            res.costs["ungated"].append(exp.run_episode(ungated, ep, c).cost)
            res.costs["gated"].append(exp.run_episode(gated, ep, c).cost)
        res.lam_end, res.gate_updates = float(gate.lam[0]), int(gate.stats["updates"])
        res.distinct_texts, res.seconds = len(texts), time.perf_counter() - tc
        log(
            f"[robustness] robot {case}: gated/classic {res.mean_cost('gated') / res.mean_cost('classic'):.4f} "
            f"ungated/classic {res.mean_cost('ungated') / res.mean_cost('classic'):.4f} λ {res.lam_end:.3f} "
            f"({res.distinct_texts} texts, {res.seconds:.0f} s)"
        )
        out.append(res)
    facts = {
        "episode_steps": T,
        "horizon": exp.config.horizon,
        "reader": "factored JointL2D (direction x timing x strength), contextual calibration",
        "gate_loss": "tailored",
        "seconds": time.perf_counter() - t0,
    }
    return out, facts
