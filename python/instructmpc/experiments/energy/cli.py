"""``instructmpc energy``: run the experiment and write its outputs.

The output directory is protected: an existing run is never overwritten without
``--overwrite`` (which first removes every file this experiment writes, so a ``--no-lm`` run
never leaves language-model files of an earlier run beside its summary), and ``--resume``
continues a killed run with the same configuration (finished days are kept, the closed loop's
run directory ``loop/`` resumes its pairs, rounds and adapter).
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import OutputDirError
from ..compat import with_added_fields
from .config import LM_METHODS, METHODS, NO_LM_METHODS, EnergyConfig
from .contexts import EVENT_NAMES, SCENARIO_NAMES, WEATHER
from .data import build_data
from .report import (
    breakdown_rows,
    method_order,
    plot_cumulative_savings,
    plot_daily_costs,
    summary_rows,
    write_csv,
    write_json,
    write_npz,
)
from .runner import REFERENCES, Experiment, Journal, true_joint_index
from .simulate import DayResult

__all__ = ["OUTPUTS", "OutputDirError", "register", "run_experiment"]

#: Everything a run may write into ``--out`` (and the names of earlier versions of this
#: experiment), removed by ``--overwrite``.
OUTPUTS: tuple[str, ...] = (
    "state.json",
    "summary.csv",
    "daily_costs.csv",
    "breakdown.csv",
    "lm_accuracy.csv",
    "references.csv",
    "interference.csv",
    "run.json",
    "probabilities.npz",
    "daily_costs.png",
    "cumulative_savings.png",
    "lm_days.jsonl",
    "loop",
    "gates",
    # earlier versions
    "daily_costs_zoom.png",
    "preferences_weather.jsonl",
    "preferences_event.jsonl",
    "adapter",
)


def prepare_out(out: Path, state: dict[str, Any], *, overwrite: bool, resume: bool) -> bool:
    """Check and prepare the output directory. Returns whether an earlier run is continued.

    Raises:
        OutputDirError: an existing run without ``overwrite``/``resume``; ``resume`` with another
            configuration or without a run to resume; both flags.
    """
    import json

    if overwrite and resume:
        raise OutputDirError("out", "--overwrite and --resume exclude each other")
    present = [n for n in OUTPUTS if (out / n).exists()]
    if resume:
        st = out / "state.json"
        if not st.exists():
            raise OutputDirError("out", f"{out} holds no run to resume (no state.json)")
        old = json.loads(st.read_text(encoding="utf-8"))
        if "config" in old:  # a run made before a field existed: the value it used
            old["config"] = with_added_fields(old["config"])
        if old != state:
            diff = sorted(k for k in set(old) | set(state) if old.get(k) != state.get(k))
            cfg = sorted(
                k
                for k in set(old.get("config", {})) | set(state["config"])
                if old.get("config", {}).get(k) != state["config"].get(k)
            )
            raise OutputDirError(
                "out", f"{out} holds a run with other settings ({', '.join(diff + cfg)}); use --overwrite"
            )
        return True
    if present and not overwrite:
        raise OutputDirError(
            "out", f"{out} already holds a run ({', '.join(present[:4])}, ...); pass --overwrite or --resume"
        )
    for n in present:
        p = out / n
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "state.json", state)
    return False


def run_experiment(
    config: EnergyConfig,
    out: Path,
    *,
    with_lm: bool = True,
    references: bool = False,
    interference: bool = False,
    overwrite: bool = False,
    resume: bool = False,
    show: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every method over ``config.days`` days and write the outputs into ``out``.

    Returns the content of ``run.json``."""
    t_start = time.perf_counter()
    out = Path(out)
    state = {"config": config.to_json(), "with_lm": with_lm}
    resumed = prepare_out(out, state, overwrite=overwrite, resume=resume)
    exp = Experiment(config, build_data(config))
    data, days = exp.data, exp.days
    results: dict[str, list[DayResult]] = {}
    base, timings = exp.no_lm(show)
    results.update(base)
    lm_info: dict[str, Any] = {}
    journal = None
    if with_lm:
        journal = Journal(out / "lm_days.jsonl")
        lm_info = exp.lm(journal, out / "loop", show, log)
        joint = lm_info.pop("joint")
        zs, cl = journal.done("zero_shot"), journal.done("closed_loop")
        for m in LM_METHODS:
            src = zs if m.startswith("zero_shot") else cl
            results[m] = [src[i].results[m] for i in range(len(days))]
        timings.update({k: lm_info.pop(k) for k in ("model_load_seconds", "zero_shot_seconds", "closed_loop_seconds")})
        _write_lm_outputs(out, exp, zs, cl, lm_info)
        if interference:
            from .interference import measure_interference

            t0 = time.perf_counter()
            rows = measure_interference(exp, joint, out / "loop", show=show, log=log)
            write_csv(out / "interference.csv", list(rows[0]), [list(r.values()) for r in rows])
            timings["interference_seconds"] = time.perf_counter() - t0
    order = method_order(results)
    rows = summary_rows(results, order)
    write_csv(out / "summary.csv", ["method", "days", "total_cost", "reduction_pct"], [list(r.values()) for r in rows])
    head = ["day_index", "day", "date", "weather", "forecast", "event", "family", "context"]
    write_csv(
        out / "daily_costs.csv",
        head + [f"{m}_{k}" for m in order for k in ("cost", "purchases", "soc_end")],
        [
            [i, d, data.dates[d], data.weather[d], data.contexts[d].forecast_weather, data.events[d],
             data.contexts[d].family, data.contexts[d].text]
            + [v for m in order for v in (round(results[m][i].cost, 5), round(results[m][i].purchases, 5),
                                          round(results[m][i].soc_end, 5))]
            for i, d in enumerate(days)
        ],
    )  # fmt: skip
    write_csv(out / "breakdown.csv", ["group", "days", *order], breakdown_rows(data, days, results, order))
    ref_rows: list[dict[str, Any]] = []
    if references:
        t0 = time.perf_counter()
        refs = exp.references(show)
        timings["references_seconds"] = time.perf_counter() - t0
        base_total = sum(r.cost for r in results["classic"])
        for name, res in refs.items():
            total = sum(r.cost for r in res)
            ref_rows.append({"reference": name, "days": len(res), "total_cost": round(total, 4),
                             "reduction_pct": round(100 * (base_total - total) / base_total, 3)})  # fmt: skip
        write_csv(out / "references.csv", list(ref_rows[0]), [list(r.values()) for r in ref_rows])
    rounds_at = [int(r.get("after_day_index", -1)) for r in lm_info.get("rounds_days", [])]
    costs = {m: [r.cost for r in results[m]] for m in order}
    plot_daily_costs(out / "daily_costs.png", costs, rounds_at)
    plot_cumulative_savings(out / "cumulative_savings.png", costs, rounds_at)
    run = {
        "config": config.to_json(),
        "with_lm": with_lm,
        "resumed": resumed,
        "summary": rows,
        "references": ref_rows,
        "seconds": timings,
        "total_seconds_this_invocation": time.perf_counter() - t_start,
        "fallbacks": {m: int(sum(r.fallbacks for r in results[m])) for m in order},
        "max_energy_balance_residual_kwh": max(r.max_balance_residual for m in order for r in results[m]),
        "pv_kwh_per_day_mean": float(data.pv[days].sum(1).mean()),
        "load_kwh_per_day_mean": float(data.load[days].sum(1).mean()),
        "weather_counts": {w: sum(data.weather[d] == w for d in days) for w in WEATHER},
        "event_counts": {e: sum(data.events[d] == e for d in days) for e in EVENT_NAMES},
        "forecast_accuracy": float(np.mean([data.contexts[d].forecast_weather == data.weather[d] for d in days])),
        "distinct_contexts": len({data.contexts[d].text for d in days}),
        "first_day": data.dates[days[0]],
        "last_day": data.dates[days[-1]],
        "lm": lm_info,
    }
    if journal is not None:
        run["lm_day_seconds_total"] = float(sum(d.seconds for d in journal.days))
    # every invocation's wall time (a resumed or re-reported run keeps the earlier ones)
    prev: list[dict[str, Any]] = []
    if resumed and (out / "run.json").exists():
        import json

        prev = list(json.loads((out / "run.json").read_text(encoding="utf-8")).get("invocations", []))
    run["invocations"] = [
        *prev,
        {"resumed": resumed, "references": references, "interference": interference,
         "seconds": run["total_seconds_this_invocation"], "parts": timings},
    ]  # fmt: skip
    write_json(out / "run.json", run)
    return run


def _write_lm_outputs(out: Path, exp: Experiment, zs: dict[int, Any], cl: dict[int, Any], info: dict[str, Any]) -> None:
    """``probabilities.npz``, ``lm_accuracy.csv`` and the rounds' days (into ``info``)."""
    data, days = exp.data, exp.days
    n = len(days)
    pz_w = np.array([zs[i].p_weather for i in range(n)])
    pz_e = np.array([zs[i].p_event for i in range(n)])
    pc_w = np.array([cl[i].p_weather for i in range(n)])
    pc_e = np.array([cl[i].p_event for i in range(n)])
    tw = np.array([WEATHER.index(data.weather[d]) for d in days])
    fw = np.array([WEATHER.index(data.contexts[d].forecast_weather) for d in days])
    te = np.array([EVENT_NAMES.index(data.events[d]) for d in days])
    rounds = np.array([cl[i].rounds for i in range(n)])
    write_npz(
        out / "probabilities.npz",
        zero_shot_weather=pz_w, zero_shot_event=pz_e, closed_loop_weather=pc_w, closed_loop_event=pc_e,
        true_weather=tw, forecast_weather=fw, true_event=te, rounds_before_day=rounds,
        true_joint=np.array([true_joint_index(data, d) for d in days]), scenario_names=np.array(SCENARIO_NAMES),
        weather_names=np.array(WEATHER), event_names=np.array(EVENT_NAMES),
    )  # fmt: skip
    info["rounds_days"] = [
        {"round": r, "after_day_index": int(np.argmax(rounds >= r)) - 1} for r in range(1, int(rounds.max()) + 1)
    ] if rounds.max() > 0 else []  # fmt: skip
    # accuracy per block of days: top-1 of each module vs the truth (weather: the realised class
    # and the forecast sentence's class; event: the true event), mean p of the true joint scenario
    edges = np.linspace(0, n, 5).astype(int)
    rows = []
    for name, pw, pe in (("zero_shot", pz_w, pz_e), ("closed_loop", pc_w, pc_e)):
        for a, b in [(0, n), *itertools.pairwise(edges)]:
            if b <= a:
                continue
            s = slice(a, b)
            joint_true = pw[s][np.arange(b - a), tw[s]] * pe[s][np.arange(b - a), te[s]]
            rows.append([
                name, f"days {a}-{b - 1}", b - a,
                round(float(np.mean(pw[s].argmax(1) == tw[s])), 4),
                round(float(np.mean(pw[s].argmax(1) == fw[s])), 4),
                round(float(np.mean(pe[s].argmax(1) == te[s])), 4),
                round(float(np.mean((pw[s].argmax(1) == tw[s]) & (pe[s].argmax(1) == te[s]))), 4),
                round(float(joint_true.mean()), 4),
                round(float(rounds[b - 1]), 0) if name == "closed_loop" else 0,
            ])  # fmt: skip
    write_csv(
        out / "lm_accuracy.csv",
        ["model", "days", "n", "weather_top1_vs_true", "weather_top1_vs_forecast", "event_top1", "joint_top1",
         "mean_p_true_joint", "rounds_by_block_end"],
        rows,
    )  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    from ...errors import require_extra

    # the weather record and the PV model (energy extra), the figures (plots: written at the end,
    # so check now), the language model unless --no-lm (llm extra; a served model too: DPO trains
    # a local copy): one line naming a missing extra, before anything runs
    needs = [(m, "energy") for m in ("pandas", "pyarrow", "pvlib", "pvanalytics")] + [("matplotlib", "plots")]
    for module, extra in needs if args.no_lm else [*needs, ("torch", "llm")]:
        require_extra(module, extra)
    config = EnergyConfig(
        days=args.days,
        seed=args.seed,
        model=args.model,
        dpo_threshold=args.dpo_threshold if args.dpo_threshold is not None else EnergyConfig.dpo_threshold,
        dpo_steps=args.dpo_steps if args.dpo_steps is not None else EnergyConfig.dpo_steps,
        dpo_batch=args.dpo_batch,
        repeats=args.repeats,
        validation=args.validation,
    )
    out = Path(args.out)
    run = run_experiment(
        config,
        out,
        with_lm=not args.no_lm,
        references=args.references,
        interference=args.interference,
        overwrite=args.overwrite,
        resume=args.resume,
        show=not args.quiet,
        log=(lambda s: print(s, file=sys.stderr)) if not args.quiet else (lambda s: None),
    )
    print(f"Energy management, {config.days} days (seed {config.seed}); outputs in {out}")
    print(f"{'method':<22}{'total cost':>12}{'reduction %':>13}")
    for r in run["summary"] + run["references"]:
        print(f"{r.get('method', r.get('reference')):<22}{r['total_cost']:>12.2f}{r['reduction_pct']:>13.2f}")
    return 0


def register(subparsers: Any) -> None:
    """Adds ``instructmpc energy``."""
    p = subparsers.add_parser(
        "energy",
        help="building energy management on the closed loop (paper, Application 2)",
        description="Building battery + PV on the real Golden, CO weather: classic, prior, zero-shot and "
        "InstructMPC (certainty-equivalent and scenario-weighted), oracle. Rows: " + ", ".join(METHODS) + ".",
    )
    p.add_argument("--days", type=int, default=500, help="experiment days, in calendar order (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--model",
        default=None,
        help="local Hugging Face checkpoint or .gguf (default: bundled SmolLM2-135M), or a server's URL"
        " http://HOST:PORT/v1 serving the bundled model (instructmpc serve-model; DPO trains a local copy)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=0,
        help="windows per text per day that form pairs (default 0: a text forms pairs once; docs/loop.md)",
    )
    p.add_argument(
        "--validation",
        type=float,
        default=None,
        help="share of store texts each DPO round is validated on (default: none; docs/loop.md)",
    )
    p.add_argument("--dpo-threshold", type=int, default=None,
                   help=f"new pairs per DPO round, rounds repeat (default {EnergyConfig.dpo_threshold})")  # fmt: skip
    p.add_argument("--dpo-steps", type=int, default=None,
                   help=f"optimizer steps per module and round (default {EnergyConfig.dpo_steps})")  # fmt: skip
    p.add_argument("--dpo-batch", type=int, default=EnergyConfig.dpo_batch, help="contexts per DPO step")
    p.add_argument("--no-lm", action="store_true", help="only " + ", ".join(NO_LM_METHODS) + " (no language model)")
    p.add_argument("--references", action="store_true",
                   help="also the one-hot 'perfect reader' references (" + ", ".join(REFERENCES)
                   + "; both controllers) -> references.csv")  # fmt: skip
    p.add_argument(
        "--interference",
        action="store_true",
        help="after the run, measure the interference between the two modules' DPO -> interference.csv",
    )
    p.add_argument("--out", default="results/energy", help="output directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    p.add_argument("--resume", action="store_true", help="continue the (killed) run in --out")
    # one spelling for every command (robot has it too); robot's earlier one is a hidden alias
    p.add_argument("--quiet", action="store_true", dest="quiet", help="no progress bars and no log lines")
    p.add_argument("--no-progress", action="store_true", dest="quiet", help=argparse.SUPPRESS)
    p.set_defaults(func=_run)
