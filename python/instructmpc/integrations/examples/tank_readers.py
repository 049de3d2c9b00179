"""The tank example's readers: the direct L2D, the channel L2D, and how the channel reader's wording
was chosen (on the scenario history's messages, never on the evaluation episodes).

The channel reader (``scoring="channel"``, ``docs/reading.md``) needs one sentence stating each
scenario. :data:`WORDINGS` holds the candidates; :func:`select_channel` reads the messages of the
first history episodes (the episodes :func:`~.tank_events.scenario_library` estimates the scenarios
from: same seed, same order) with every candidate, with and without the few-shot examples, with
and without contextual calibration, and keeps the variant whose forecast mean is closest to the
history's inflow windows (the squared error the MPC's forecast makes, :func:`forecast_error`).
The direct reader is scored on the same messages, so that the example can say which of the two
reads this world better before it sees an evaluation episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...errors import InvalidArgumentError
from ...l2d.core import LanguageToDistribution
from ...l2d.scenarios import ScenarioLibrary
from . import tank_events as ev

__all__ = [
    "CHANNEL",
    "HISTORY_SEED",
    "HISTORY_T",
    "WORDINGS",
    "ChannelChoice",
    "ChannelSettings",
    "forecast_error",
    "history_episodes",
    "make_channel_reader",
    "make_reader",
    "reader_scores",
    "select_channel",
]

#: Seed and episode length of the scenario history (:func:`~.tank_events.scenario_library`'s defaults).
HISTORY_SEED = 2024
HISTORY_T = 120

#: Candidate sentences stating each scenario of the ``"kinds"`` set, for the channel reader:
#: ``"library"`` is the scenario library's own descriptions (:data:`~.tank_events._DESCRIPTIONS`),
#: ``"water"`` says what happens to the tank's water, ``"sources"`` names where the water comes
#: from or goes to (the words of the operator's messages). The ``"phases"`` set has only the
#: library's descriptions.
WORDINGS: dict[str, dict[str, dict[str, str]]] = {
    "kinds": {
        "library": {},  # filled from the library: the descriptions saved with the scenarios
        "water": {
            "quiet": "no water is added to or taken from the tank, nothing is scheduled",
            "surge": "extra water is flowing into the tank, or will arrive within minutes",
            "draw": "water is being taken out of the tank, or will be within minutes",
        },
        "sources": {
            "quiet": "routine operation, no release upstream and no withdrawal planned",
            "surge": "storm water, a dam release or the upstream gate brings extra water into the tank",
            "draw": "the fire brigade, the irrigation pumps or a tanker truck take water out of the tank",
        },
    },
    "phases": {"library": {}},
}


@dataclass(frozen=True)
class ChannelSettings:
    """A channel reader's variant (:func:`make_channel_reader`) and the reader chosen to gate.

    Attributes:
        wording: a key of :data:`WORDINGS`. examples: the few-shot examples in every prompt.
        calibrated: contextual calibration on :data:`~.tank_events.CALIBRATION`.
        best_reader: ``"direct"`` or ``"channel"``: the reader with the smaller forecast error on
            the history (the one the example gates).
    """

    wording: str
    examples: bool
    calibrated: bool
    best_reader: str


#: The variant :func:`select_channel` chose on the history, as committed in
#: ``results/do-mpc/channel_selection.json`` (a test checks that they agree).
CHANNEL = ChannelSettings(wording="sources", examples=False, calibrated=True, best_reader="channel")


def history_episodes(n: int, *, T: int = HISTORY_T, seed: int = HISTORY_SEED) -> list[ev.TankEpisode]:
    """The first ``n`` of the scenario history's episodes (drawn as
    :func:`~.tank_events.scenario_library` draws them: one generator, episodes in order)."""
    rng = np.random.default_rng(seed)
    return [ev.episode(rng, T) for _ in range(n)]


def make_reader(library: ScenarioLibrary, scenarios: str, model: Any = None) -> LanguageToDistribution:
    """The direct L2D of the example: the task line, one few-shot example per phase, and contextual
    calibration on content-free messages (removes the model's bias toward some names)."""
    return LanguageToDistribution(
        library, ev.TASKS[scenarios], model, examples=ev.EXAMPLES[scenarios], calibration=ev.CALIBRATION
    )


def make_channel_reader(
    library: ScenarioLibrary,
    scenarios: str,
    model: Any = None,
    *,
    wording: str = "library",
    examples: bool = False,
    calibrated: bool = False,
) -> LanguageToDistribution:
    """The channel L2D: the same task line, each scenario stated by the sentence of ``wording``
    (:data:`WORDINGS`), optionally the few-shot examples and the contextual calibration of the
    direct reader.

    Raises:
        InvalidArgumentError: an unknown ``wording`` for this scenario set.
    """
    ev.label("quiet", scenarios)
    if wording not in WORDINGS[scenarios]:
        raise InvalidArgumentError("wording", f"expected one of {sorted(WORDINGS[scenarios])}, got {wording!r}")
    descriptions = WORDINGS[scenarios][wording] or dict(library.descriptions)
    return LanguageToDistribution(
        library,
        ev.TASKS[scenarios],
        model,
        examples=ev.EXAMPLES[scenarios] if examples else (),
        calibration=ev.CALIBRATION if calibrated else (),
        scoring="channel",
        descriptions=descriptions,
    )


def forecast_error(p: NDArray[np.float64], trajectories: NDArray[np.float64], inflow: NDArray[np.float64]) -> float:
    """Mean over the steps of ``Σ_j (ŵ_{t+j|t} − d_{t+j})²`` (m⁶/min², ``j < k``), ``ŵ = p @ W``,
    over the windows that end inside the episode.

    Args:
        p: ``(T, S)`` probabilities of one episode. trajectories: ``(S, k, 1)``. inflow: ``(T,)``.
    """
    k = trajectories.shape[1]
    T = len(inflow) - k + 1
    if T < 1:
        raise InvalidArgumentError("inflow", f"an episode of {len(inflow)} steps has no window of {k}")
    mean = np.einsum("ts,skn->tkn", p[:T], trajectories)
    return float(np.mean(np.sum((mean - ev.windows(inflow, k)[:T]) ** 2, axis=(1, 2))))


def reader_scores(
    reader: LanguageToDistribution, episodes: Sequence[ev.TankEpisode], scenarios: str
) -> dict[str, float]:
    """``accuracy`` (the most probable scenario is the true one), ``mean_p_true`` and
    ``forecast_error`` (:func:`forecast_error`, averaged over the episodes) of ``reader`` on
    ``episodes`` (scored in one batch)."""
    texts = [t for e in episodes for t in e.texts]
    P = reader.probabilities(texts)
    truth = np.array([reader.names.index(ev.label(ph, scenarios)) for e in episodes for ph in e.phases])
    offsets = np.cumsum([0] + [e.T for e in episodes])
    err = [
        forecast_error(P[offsets[i] : offsets[i + 1]], reader.trajectories, e.inflow) for i, e in enumerate(episodes)
    ]
    return {
        "accuracy": float(np.mean(P.argmax(axis=1) == truth)),
        "mean_p_true": float(np.mean(P[np.arange(len(truth)), truth])),
        "forecast_error": float(np.mean(err)),
    }


@dataclass
class ChannelChoice:
    """What :func:`select_channel` measured and chose.

    Attributes:
        rows: one dict per variant (``reader``, ``wording``, ``examples``, ``calibrated`` and the
            :func:`reader_scores`): the direct reader first, then the forecast errors of no
            forecast (``zero``) and of the true scenario (``perfect_reader``), then the channel
            variants in the order tried.
        reader: the chosen channel reader (the calibrated one is a view sharing the scores' cache).
        wording, examples, calibrated: its settings.
        best: ``"direct"`` or ``"channel"``: the reader with the smaller history forecast error.
    """

    rows: list[dict[str, Any]]
    reader: LanguageToDistribution
    wording: str
    examples: bool
    calibrated: bool
    best: str


def select_channel(
    library: ScenarioLibrary,
    scenarios: str,
    direct: LanguageToDistribution,
    episodes: Sequence[ev.TankEpisode],
    *,
    wordings: Sequence[str] | None = None,
    log: Any = None,
) -> ChannelChoice:
    """Score the history ``episodes`` with ``direct`` and with the channel variants (on
    ``direct``'s model), in two stages: every wording without the few-shot examples, each with
    calibration off and on; then the best wording with the examples too (the examples are in
    every scenario's prompt, so they roughly double the reading's cost: tried once). The variant
    with the smallest forecast error is chosen (ties: the first tried).

    Raises:
        InvalidArgumentError: an unknown wording, or no episodes.
    """
    if not episodes:
        raise InvalidArgumentError("episodes", "the selection needs at least one history episode")
    names = list(WORDINGS[scenarios]) if wordings is None else list(wordings)
    rows: list[dict[str, Any]] = [
        {"reader": "direct", "wording": "", "examples": True, "calibrated": True}
        | reader_scores(direct, episodes, scenarios)
    ]
    W, S = library.trajectories, len(library)
    for ref in ("zero", "perfect_reader"):  # the scale of the error: no forecast, the true scenario
        err = [
            forecast_error(
                np.zeros((e.T, S))
                if ref == "zero"
                else np.eye(S)[[library.index(ev.label(ph, scenarios)) for ph in e.phases]],
                W,
                e.inflow,
            )
            for e in episodes
        ]
        rows.append({"reader": ref, "wording": "", "examples": "", "calibrated": "", "accuracy": "", "mean_p_true": ""})
        rows[-1]["forecast_error"] = float(np.mean(err))
    best: tuple[float, LanguageToDistribution, str, bool, bool] | None = None

    def trial(wording: str, examples: bool) -> None:
        nonlocal best
        raw = make_channel_reader(library, scenarios, direct.backend, wording=wording, examples=examples)
        for calibrated in (False, True):
            reader = raw.with_calibration(ev.CALIBRATION) if calibrated else raw  # shares raw's scores
            scores = reader_scores(reader, episodes, scenarios)
            row = {"reader": "channel", "wording": wording, "examples": examples, "calibrated": calibrated} | scores
            rows.append(row)
            if log:
                log(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
            if best is None or scores["forecast_error"] < best[0]:
                best = (scores["forecast_error"], reader, wording, examples, calibrated)

    for wording in names:
        trial(wording, False)
    assert best is not None
    trial(best[2], True)
    overall = "channel" if best[0] < float(rows[0]["forecast_error"]) else "direct"
    return ChannelChoice(rows, best[1], best[2], best[3], best[4], overall)


SELECTION_COLUMNS = ("reader", "wording", "examples", "calibrated", "accuracy", "mean_p_true", "forecast_error")


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m instructmpc.integrations.examples.tank_readers --out DIR``: the
    channel reader's selection on the history, written to ``DIR/channel_selection.csv`` (and
    ``DIR/channel_selection.json``: the episodes, the wordings, the choice)."""
    import argparse
    import json
    import time
    from pathlib import Path

    from ..._durable import atomic_write_text

    ap = argparse.ArgumentParser(prog="python -m instructmpc.integrations.examples.tank_readers")
    ap.add_argument("--out", default="results/do-mpc", help="output directory")
    ap.add_argument("--history-episodes", type=int, default=1, help="history episodes read (120 messages each)")
    ap.add_argument("--n-horizon", type=int, default=10)
    ap.add_argument("--wordings", nargs="+", default=None, choices=sorted(WORDINGS["kinds"]))
    args = ap.parse_args(argv)
    start = time.perf_counter()
    library = ev.scenario_library(args.n_horizon, "kinds")
    direct = make_reader(library, "kinds")
    episodes = history_episodes(args.history_episodes)
    choice = select_channel(library, "kinds", direct, episodes, wordings=args.wordings, log=print)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [",".join(SELECTION_COLUMNS)]
    for row in choice.rows:
        lines.append(",".join(f"{row[c]:.6g}" if isinstance(row[c], float) else str(row[c]) for c in SELECTION_COLUMNS))
    atomic_write_text(out / "channel_selection.csv", "\n".join(lines) + "\n")
    info = {
        "history": {
            "episodes": args.history_episodes,
            "T": HISTORY_T,
            "seed": HISTORY_SEED,
            "messages": sum(e.T for e in episodes),
        },
        "criterion": "forecast_error: mean over steps of sum_j (p @ W - d)^2 over the windows inside the episode",
        "wordings": {w: WORDINGS["kinds"][w] or dict(library.descriptions) for w in args.wordings or WORDINGS["kinds"]},
        "chosen": {"wording": choice.wording, "examples": choice.examples, "calibrated": choice.calibrated},
        "best_reader": choice.best,
        "model": str(getattr(direct.backend, "identifier", type(direct.backend).__name__)),
        "seconds": round(time.perf_counter() - start, 1),
        "command": "python -m instructmpc.integrations.examples.tank_readers --out results/do-mpc",
    }
    atomic_write_text(out / "channel_selection.json", json.dumps(info, indent=2) + "\n")
    print(f"chose {info['chosen']}, best reader {choice.best}; wrote {out}/channel_selection.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
