"""The energy cases: the energy experiment's first days and their texts, its two-module reader,
classic MPC, and the zero-shot loop (certainty-equivalent battery) without and with the gate."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from ...loop import InstructMPC, TrustGate
from ..energy.config import HOURS, EnergyConfig
from ..energy.data import build_data
from ..energy.runner import Experiment
from .cases import energy_text
from .config import RobustnessConfig
from .result import CaseResult

__all__ = ["energy_days", "energy_experiment", "run_energy"]


def energy_experiment(cfg: RobustnessConfig) -> Experiment:
    """The energy experiment of the default configuration (its days, texts, plant and reader)."""
    ecfg = EnergyConfig(model=cfg.model)
    return Experiment(ecfg, build_data(ecfg))


def energy_days(exp: Experiment, cfg: RobustnessConfig) -> tuple[list[int], list[int]]:
    """``(warm-up days, evaluation days)``: the first experiment days, in calendar order."""
    days = exp.days[: cfg.energy_warmup + cfg.energy_eval]
    return days[: cfg.energy_warmup], days[cfg.energy_warmup :]


def case_experiment(exp: Experiment, case: str, days: list[int]) -> Experiment:
    """``exp`` with the texts of ``days`` rewritten by ``case`` (the record itself is shared)."""
    ctx = dict(exp.data.contexts)
    for d in days:
        ctx[d] = replace(ctx[d], text=energy_text(case, ctx[d]))
    return Experiment(exp.config, replace(exp.data, contexts=ctx))


def run_energy(
    cfg: RobustnessConfig, backend: Any, log: Callable[[str], None] = lambda _: None
) -> tuple[list[CaseResult], dict[str, Any]]:
    """Every case of ``cfg`` on the building battery; returns the results and facts of the run.

    One loop episode is one day. The un-gated loop (``learning=False``, no gate) runs the
    evaluation days only; the gated loop runs the warm-up days first and carries λ into the
    evaluation (its loss: the mse surrogate, the controller is not an LqMpc). Both share one
    reader (one cache: each distinct text is scored once).

    Args:
        cfg: sizes, cases, λ_0.
        backend: the scoring backend.
    """
    t0 = time.perf_counter()
    exp = energy_experiment(cfg)
    warm, evals = energy_days(exp, cfg)
    joint = exp.make_l2d(backend)
    zero = np.zeros((1, HOURS + exp.config.horizon))
    classic = [exp.run_fixed(d, exp.controller("ce"), zero, [1.0]).cost for d in evals]
    out = []
    for case in cfg.cases:
        tc = time.perf_counter()
        cexp = case_experiment(exp, case, warm + evals)
        res = CaseResult("energy", case, {"classic": list(classic)})
        gate = TrustGate(cfg.lam0, step="adaptive")
        ce_g, ce_u = cexp.controller("ce"), cexp.controller("ce")
        gated = InstructMPC(ce_g, joint, None, learning=False, gate=gate)
        ungated = InstructMPC(ce_u, joint, None, learning=False)
        joint.prefetch(list(dict.fromkeys(cexp.data.contexts[d].text for d in warm + evals)))  # batched scoring
        res.gated_warmup = [cexp.loop_day(gated, d, ce_g, learn=False).cost for d in warm]
        res.lam_after_warmup = float(gate.lam[0])
        res.costs["ungated"], res.costs["gated"] = [], []
        for d in evals:
            res.costs["ungated"].append(cexp.loop_day(ungated, d, ce_u, learn=False).cost)
            res.costs["gated"].append(cexp.loop_day(gated, d, ce_g, learn=False).cost)
        res.lam_end, res.gate_updates = float(gate.lam[0]), int(gate.stats["updates"])
        res.distinct_texts = len({cexp.data.contexts[d].text for d in warm + evals})
        res.seconds = time.perf_counter() - tc
        log(
            f"[robustness] energy {case}: gated/classic {res.mean_cost('gated') / res.mean_cost('classic'):.4f} "
            f"ungated/classic {res.mean_cost('ungated') / res.mean_cost('classic'):.4f} λ {res.lam_end:.3f} "
            f"({res.distinct_texts} texts, {res.seconds:.0f} s)"
        )
        out.append(res)
    facts = {
        "days": {"warmup": [int(d) for d in warm], "evaluation": [int(d) for d in evals]},
        "horizon": exp.config.horizon,
        "reader": "JointL2D weather x event (additive), zero-shot template",
        "controller": "certainty-equivalent battery MPC (the energy experiment's zero_shot row)",
        "gate_loss": "mse",
        "seconds": time.perf_counter() - t0,
    }
    return out, facts
