"""``instructmpc robot --live``: the closed loop on one episode whose contexts are typed lines."""

from __future__ import annotations

import queue
import sys
import threading
import time
from typing import Any

from .runner import EpisodeResult, RobotExperiment

__all__ = ["run_live"]


def run_live(exp: RobotExperiment, step_seconds: float, stream: Any = None) -> EpisodeResult:
    """One closed-loop episode whose contexts are lines read from ``stream`` (stdin): each line
    becomes the context from the next step on. The loop is the experiment's (its run directory,
    ``<out>/run``: pairs and DPO rounds go on as in the experiment); the pairs are labelled with
    the disturbances of the episode this run actually simulates."""
    stream = sys.stdin if stream is None else stream
    lines: queue.Queue[str] = queue.Queue()

    def reader() -> None:
        for line in stream:
            lines.put(line.rstrip("\n"))

    threading.Thread(target=reader, daemon=True).start()
    current = ["No wind reports."]

    def feed(t: int) -> str:
        if t > 0 and step_seconds > 0:
            time.sleep(step_seconds)
        while True:
            try:
                current[0] = lines.get_nowait()
                print(f"t={t:3d} new context: {current[0]!r}", flush=True)
            except queue.Empty:
                break
        return current[0]

    gusts = set(exp.env.gust_steps)

    def on_step(t: int, forecast: Any, err: float) -> None:
        mark = " <- gust" if t in gusts else ""
        p = forecast.probabilities
        print(f"t={t:3d} predicted {forecast.top():>22s} (p={p.max():.2f})  error {err:6.3f}{mark}", flush=True)

    print(
        "live: type a context line (e.g. 'Weather radar: a strong gust from the west arrives now.') and press Enter",
        flush=True,
    )
    loop = exp.loop
    ep, _ = exp.episode(loop.episodes, warmup=True)  # a fresh wind episode each live session
    res = exp.run_episode(loop, ep, feed, on_step=on_step)
    print(f"live episode cost {res.cost:.2f}; pairs in store {loop.pairs}; DPO rounds {loop.rounds_done}", flush=True)
    return res
