"""Would round validation have caught the robot's round-3 collapse? A replay of the committed run.

The committed robot run (``results/robot/run``, made without validation) ran three DPO rounds on
the store's first 241, 482 and 721 pairs; its held-out *families* (``heldout.csv``) went 0.60 →
0.65 → 0.33 in joint accuracy at gust steps while the training families reached 1.00. The store
holds only training families, so round validation (``loop/round_check.py``) can only see texts of
those families that it held out. This script replays the three rounds from the committed store
with the loop's validation (the same settings as the committed run, the same per-module store
prefixes, ``run_round`` with ``validation``) and writes, per round, the held-out store measure
before and after (what the loop decides on) beside the held-out families' accuracies (what the
issue's target measures), for a tolerance that never rejects (the measure alone) and for the
loop's default (rejections change the later rounds).

    .venv/bin/python scripts/robot_round_validation.py --out results/robot/round_validation.csv

It reads the committed files and writes only ``--out`` (the experiment's scratch directory is a
temporary one). Bundled model, about 10 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from instructmpc.experiments.robot.config import RobotExperimentConfig
from instructmpc.experiments.robot.runner import RobotExperiment
from instructmpc.finetune.store import PreferenceStore
from instructmpc.loop.rundir import MemoryPairStore
from instructmpc.loop.training import run_round

RUN = Path("results/robot/run")
COLUMNS = [
    "tolerance", "validation", "round", "pairs_in_store", "heldout_store_pairs", "store_accuracy_before",
    "store_accuracy_after", "rejected", "families_heldout_accuracy_gust_steps",
    "families_heldout_direction_accuracy_gust_steps", "families_train_accuracy_gust_steps", "seconds",
]  # fmt: skip


def prefixes() -> list[dict[str, int]]:
    """Per round, each module's store size when the committed round ran (its adapter's metadata)."""
    out = []
    for d in sorted((RUN / "adapters").glob("round-*")):
        meta = json.loads((d / "instructmpc_adapter.json").read_text(encoding="utf-8"))
        out.append({m: int(v["pairs_in_store"]) for m, v in meta["metrics"].items()})
    return out


def replay(tolerance: float, validation: float, scratch: Path) -> list[dict[str, Any]]:
    """The committed run's rounds again, each validated; one row per round."""
    cfg = RobotExperimentConfig()
    exp = RobotExperiment(cfg, scratch / f"tol-{tolerance}", progress=False)
    l2d = exp.l2d("calibrated" if cfg.calibration else "raw")
    modules = dict(l2d.modules)
    copies = scratch / "pairs"
    copies.mkdir(exist_ok=True)
    stored = {}
    for m in modules:  # read copies: opening a store may repair its tail, never touch the committed files
        shutil.copy(RUN / f"pairs-{m}.jsonl", copies / f"pairs-{m}.jsonl")
        stored[m] = PreferenceStore(copies / f"pairs-{m}.jsonl").pairs()
    rows = []
    for r, sizes in enumerate(prefixes(), start=1):
        stores = {}
        for m in modules:
            stores[m] = MemoryPairStore()
            stores[m].append(stored[m][: sizes[m]])
        t0 = time.perf_counter()
        res = run_round(
            modules, stores, cfg.dpo, round_index=r, replay=None, balance=cfg.balance, adapter_dir=None,
            pairs_total=sum(sizes.values()), validation=validation, tolerance=tolerance,
        )  # fmt: skip
        fam = exp.heldout(f"after_round_{r}", l2d)
        check = res.check
        rows.append(
            {
                "tolerance": tolerance, "validation": validation, "round": r,
                "pairs_in_store": sum(sizes.values()),
                "heldout_store_pairs": None if check is None else check.pairs,
                "store_accuracy_before": None if check is None else round(check.before, 4),
                "store_accuracy_after": None if check is None else round(check.after, 4),
                "rejected": None if check is None else check.rejected,
                "families_heldout_accuracy_gust_steps": round(fam["heldout"]["accuracy_gust_steps"], 4),
                "families_heldout_direction_accuracy_gust_steps": round(
                    fam["heldout"]["direction_accuracy_gust_steps"], 4
                ),
                "families_train_accuracy_gust_steps": round(fam["train_families"]["accuracy_gust_steps"], 4),
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )  # fmt: skip
        print(rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/robot/round_validation.csv")
    ap.add_argument("--validation", type=float, default=0.2, help="share of store texts held out")
    ap.add_argument("--tolerances", type=float, nargs="+", default=[1.0, 0.02], help="1.0 never rejects")
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for tol in args.tolerances:
            rows += replay(tol, args.validation, Path(tmp))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
