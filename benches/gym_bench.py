"""Overhead of the Gymnasium API on the robot: 1,000 steps with a fixed action.

    PYTHONPATH=python python benches/gym_bench.py [--steps 1000] [--repeats 5]

Times (best of ``--repeats``):

- ``gymnasium``: ``gymnasium.make("instructmpc/RobotWind-v0")`` (with the wrappers ``make`` adds:
  order enforcing, the passive checker) stepped ``--steps`` times with ``u = [0.1, -0.1]``,
  resetting when an episode ends (every 240 steps: the reset draws the wind and writes the
  contexts, as the runner's episode does);
- ``unwrapped``: the same on ``env.unwrapped`` (no wrappers);
- ``plant``: the bare loop ``x = plant.step(x, u, w_t)``, ``plant.stage_cost(x, u)`` over the
  same number of steps, the disturbances drawn beforehand (no contexts, no observation dicts).

Prints the three times, the ratio gymnasium / plant, and whether the target (1,000 steps through
the Gymnasium API in at most 1 s) holds. A benchmark, not a test: nothing fails on a slow machine.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np


def best_of(fn: Callable[[], None], repeats: int) -> float:
    """The fastest of ``repeats`` runs of ``fn`` (seconds)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    import gymnasium

    import instructmpc.gym  # noqa: F401  (registers the environments)

    u = np.array([0.1, -0.1])
    env = gymnasium.make("instructmpc/RobotWind-v0")
    raw = env.unwrapped

    def through(e: gymnasium.Env) -> Callable[[], None]:  # type: ignore[type-arg]
        def run() -> None:
            e.reset(seed=0)
            for _ in range(args.steps):
                _, _, done, _, _ = e.step(u)
                if done:
                    e.reset()

        return run

    plant = raw.plant  # type: ignore[attr-defined]
    rng = np.random.default_rng(0)
    eps = [plant.episode(rng) for _ in range(args.steps // plant.T + 1)]
    w = np.concatenate([ep.w for ep in eps])[: args.steps]

    def bare() -> None:
        x = plant.x0()
        for t in range(args.steps):
            if t % plant.T == 0:
                x = plant.x0()
            plant.stage_cost(x, u)
            x = plant.step(x, u, w[t])

    t_gym = best_of(through(env), args.repeats)
    t_raw = best_of(through(raw), args.repeats)
    t_plant = best_of(bare, args.repeats)
    print(f"{args.steps} robot steps, best of {args.repeats}:")
    print(f"  gymnasium.make (wrapped): {t_gym * 1e3:8.1f} ms  ({t_gym / args.steps * 1e6:6.1f} µs/step)")
    print(f"  env.unwrapped:            {t_raw * 1e3:8.1f} ms  ({t_raw / args.steps * 1e6:6.1f} µs/step)")
    print(f"  bare plant loop:          {t_plant * 1e3:8.1f} ms  ({t_plant / args.steps * 1e6:6.1f} µs/step)")
    print(f"  ratio gymnasium / plant:  {t_gym / t_plant:8.1f}")
    per_1000 = t_gym / args.steps * 1000
    print(f"  target <= 1 s per 1,000 steps: {'met' if per_1000 <= 1.0 else 'MISSED'} ({per_1000:.3f} s)")


if __name__ == "__main__":
    main()
