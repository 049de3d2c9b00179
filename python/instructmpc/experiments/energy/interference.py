"""Interference between the two L2D modules that share one LoRA adapter.

The weather and event modules share the language model, so a DPO round for one module moves the
other. This measures it on the pairs the closed loop stored: starting each time from the un-tuned
model, train on

- the weather pairs only, the event pairs only,
- both, one module after the other (weather, then event: separate rounds on the shared adapter),
- both in one interleaved round (:func:`~instructmpc.finetune.dpo.dpo_round_modules`, steps
  round-robin over the modules with one optimizer: what the loop's round does),

and score every module afterwards on the context texts (every sixth text of the training
paraphrase families, and of the held-out families the loop never saw): top-1 accuracy of the
weather module against the forecast sentence's class, of the event module against the event,
and the mean probability of the right class.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ...finetune.store import PreferenceStore
from .contexts import EVENT_NAMES, HELD_OUT_FAMILIES, TRAIN_FAMILIES, WEATHER, all_texts

__all__ = ["CONDITIONS", "measure_interference"]

#: Training conditions: which modules are trained, in which order.
CONDITIONS: dict[str, tuple[str, ...]] = {
    "untuned": (),
    "weather_only": ("weather",),
    "event_only": ("event",),
    "weather_then_event": ("weather", "event"),
    "interleaved": ("weather+event",),
}


def _evaluate(joint: Any, texts: list[tuple[str, str, str, int]]) -> dict[str, float]:
    ctx = [t[0] for t in texts]
    p = joint.module_probabilities(ctx)
    wi = np.array([WEATHER.index(t[1]) for t in texts])
    ei = np.array([EVENT_NAMES.index(t[2]) for t in texts])
    r = np.arange(len(texts))
    return {
        "weather_top1": float(np.mean(p["weather"].argmax(1) == wi)),
        "weather_p_right": float(p["weather"][r, wi].mean()),
        "event_top1": float(np.mean(p["event"].argmax(1) == ei)),
        "event_p_right": float(p["event"][r, ei].mean()),
    }


def measure_interference(
    exp: Any,
    joint: Any,
    run_dir: Path,
    *,
    steps_factor: int = 1,
    every: int = 6,
    show: bool = True,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Rows ``condition, family set, n, weather_top1, weather_p_right, event_top1, event_p_right,
    train_seconds`` (see the module docstring).

    Args:
        exp: the :class:`~.runner.Experiment` (config, DPO settings, L2D factory).
        joint: the run's JointL2D (its backend is reused for nothing: each condition loads a fresh
            copy of the un-tuned model).
        run_dir: the loop's run directory whose pair stores are used.
        steps_factor: each module is trained for ``steps_factor x dpo_steps`` steps on up to
            ``steps_factor x dpo_max_pairs`` of its stored pairs.
        every: score every ``every``-th context text.
    """
    from dataclasses import replace

    from ...finetune.dpo import dpo_round, dpo_round_modules

    pairs = {m: PreferenceStore(run_dir / f"pairs-{m}.jsonl").pairs() for m in ("weather", "event")}
    base = exp.dpo_settings()
    settings = replace(
        base,
        max_steps=base.max_steps * steps_factor,
        max_pairs=None if base.max_pairs is None else base.max_pairs * steps_factor,
    )
    sets = {
        "train_families": all_texts(TRAIN_FAMILIES)[::every],
        "held_out_families": all_texts(sorted(HELD_OUT_FAMILIES))[::every],
    }
    rows: list[dict[str, Any]] = []
    for cond, order in CONDITIONS.items():
        fresh = exp.make_l2d()
        t0 = time.perf_counter()
        for m in order:
            if m == "weather+event":
                parts = [(fresh.modules[k], pairs[k]) for k in ("weather", "event") if pairs[k]]
                dpo_round_modules(parts, settings, round_index=1)
            elif pairs[m]:
                dpo_round(fresh.modules[m], pairs[m], settings, round_index=1, pairs_in_store=len(pairs[m]))
        train_s = time.perf_counter() - t0
        fresh.clear_cache()
        for name, texts in sets.items():
            ev = _evaluate(fresh, texts)
            rows.append({"condition": cond, "texts": name, "n": len(texts), **{k: round(v, 4) for k, v in ev.items()},
                         "train_seconds": round(train_s, 1)})  # fmt: skip
        log(f"interference {cond}: " + ", ".join(f"{r['texts']} w {r['weather_top1']:.2f} e {r['event_top1']:.2f}"
                                                 for r in rows[-2:]))  # fmt: skip
    return rows
