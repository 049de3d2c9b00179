"""The gated rows of the robot experiment: the trust gate (:class:`~instructmpc.TrustGate`) on the
zero-shot reader and on the learning loop.

- ``zero_shot_gated``: the gate on the best un-gated zero-shot reader of the committed run, the
  calibrated one (``zero_shot_calibrated``; the raw template when ``calibration=False``), no
  DPO; it learns λ through the warm-up episodes and keeps learning through the evaluation
  episodes (the same chain as the affine head's).
- ``instructmpc_gated``: a shadow of the ``instructmpc`` loop: the same L2D, so it gets the
  probabilities of the very model the DPO rounds are tuning at each step (the L2D's cache: no
  extra scoring), its own copy of the plant, and the gate between the forecast and its controller.
  Contexts and disturbances do not depend on the controller, so the ungated loop's pairs and
  rounds are the gated loop's too.

The gates run on in-memory loops; their state is saved after every episode in
``run/<method>-gate.npz`` (the gate's own :meth:`~instructmpc.TrustGate.state`), so a resumed run
continues them from the last finished episode.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..._durable import atomic_savez
from .ogd import chain

__all__ = ["LOOP_GATED", "ZERO_SHOT_GATED", "GatedShadow", "make_gate", "run_zero_shot_gated"]

ZERO_SHOT_GATED = "zero_shot_gated"
LOOP_GATED = "instructmpc_gated"


def make_gate(cfg: Any) -> Any:
    """The configured trust gate (``gate_lam0``, ``gate_step``; loss: the tailored one of the LQ MPC)."""
    from ...loop import TrustGate

    return TrustGate(cfg.gate_lam0, step=cfg.gate_step)


class GatedShadow:
    """A gated, non-learning loop on ``l2d`` whose gate state lives in ``run/<method>-gate.npz``.

    Attributes:
        loop: the :class:`~instructmpc.InstructMPC` (``learning=False``, in memory).
        gate: its :class:`~instructmpc.TrustGate`.
    """

    def __init__(self, exp: Any, method: str, l2d: Any) -> None:
        from ...loop import InstructMPC

        self.exp, self.method = exp, method
        self.gate = make_gate(exp.config)
        self.loop = InstructMPC(exp.mpc, l2d, None, learning=False, gate=self.gate, episode_length=exp.config.T)
        self.path = exp.run_dir / f"{method}-gate.npz"
        if self.path.exists():
            with np.load(self.path, allow_pickle=False) as z:
                self.gate.restore(z)
        self.st: dict[str, Any] = exp.state.setdefault(method, {"warmup_costs": []})

    def finished(self, kind: str, e: int, res: Any) -> None:
        """Record the shadow's finished episode (``kind`` ``"warmup"`` or ``"eval"``) and save the
        gate after it; ``res`` is its :class:`~.runner.EpisodeResult`."""
        atomic_savez(self.path, **self.gate.state())
        self.st["lambda"] = [float(v) for v in self.gate.lam]
        self.st["gate"] = {"tau": int(self.gate.tau), **{k: float(v) for k, v in self.gate.stats.items()}}
        self.st.setdefault("lambda_after_episode", []).append(self.st["lambda"][0])
        if kind == "eval":
            self.exp._record(self.method, e, res)  # saves the state too
        else:
            self.st["warmup_costs"].append(res.cost)
            self.exp._save_state()


def run_zero_shot_gated(exp: Any, bar: Any) -> None:
    """Runs (or resumes) ``zero_shot_gated`` through the warm-up and evaluation episodes."""
    cfg = exp.config
    shadow = GatedShadow(exp, ZERO_SHOT_GATED, exp.l2d("calibrated" if cfg.calibration else "raw"))
    items = chain(exp)
    done = int(shadow.st.setdefault("chain_done", 0))
    bar.update(done)
    t0 = time.perf_counter()
    for i in range(done, len(items)):
        kind, e = items[i]
        ep, ctx = exp.episode(e, warmup=kind == "warmup")
        res = exp.run_episode(shadow.loop, ep, ctx)
        shadow.st["chain_done"] = i + 1
        shadow.finished(kind, e, res)
        bar.update(1)
    if done < len(items):
        exp.timings[f"{ZERO_SHOT_GATED}_s"] = time.perf_counter() - t0
