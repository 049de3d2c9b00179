"""The DPO learner: preference pairs from revealed windows, DPO rounds on the language model.

For each revealed window the distance rule ranks the step's scenarios and the pairs go durably to
the store, at most ``repeats`` windows per text per episode (:mod:`.repeats`: what a text that
repeats gives, and what ``threshold`` counts; ``repeats=0`` is the earlier first-seen rule, a
text gives pairs once). Every ``threshold`` new first-window pairs a round fine-tunes the model
(:mod:`.training`: inline, or in a background worker while control goes on with the previous
adapter); its adapter is installed where scoring happens
(:func:`~instructmpc.l2d.adapters.install_adapter`: the local model, or the server).

A round that fails does not stop control: a :class:`TrainingFailedWarning`, the pairs stay,
the next attempt comes after ``threshold`` more pairs. A round killed with the process leaves
no complete adapter directory, so it is not counted: after a restart it is redone as soon as the
next new pairs arrive (the round is due again then, not at the first observation). An episode the
run did not finish is taken back to its start on reopening (:mod:`.resume`): its pairs and the
rounds trained on them are moved aside, so that its replay does not score with what it taught.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from ..errors import (
    InvalidArgumentError,
    LoopStateError,
    TrainingFailedWarning,
    UnfinishedEpisodeWarning,
    check_int,
    check_real,
)
from ..finetune.dpo import DpoSettings
from ..finetune.pairs import PreferencePair, preference_pairs
from ..l2d.backend import ScoringBackend, TrainableBackend, is_served
from ..l2d.core import LanguageToDistribution
from ..l2d.joint import JointL2D
from .forecast import Forecast
from .repeats import RepeatIndex
from .resume import base_weights
from .rundir import MemoryRunDir, PairStore, RunStorage, SeenContexts
from .steps import RevealedWindow, StepRecord
from .training import BackgroundTrainer, RoundResult, run_round

__all__ = ["DpoLearner", "DpoLearnerSettings", "PairRule", "Training"]

PairRule = Literal["hardest", "best_vs_rest", "all"]
Training = Literal["inline", "background"]


@dataclass(frozen=True)
class DpoLearnerSettings:
    """When the DPO learner forms pairs and runs rounds (the arguments of
    :class:`~instructmpc.InstructMPC` of the same names; validated here).

    Attributes:
        threshold: new pairs per round (>= 1).
        rounds: at most this many rounds (>= 0; ``None``: no limit).
        dpo: one round's LoRA / DPO settings.
        training: ``"inline"`` or ``"background"``.
        pair_rule: ``"hardest"``, ``"best_vs_rest"`` or ``"all"``.
        pairs_per_step: cap on pairs per revealed step (>= 1; ``None``: no cap).
        balance: class-balance a round's pairs over the chosen scenario.
        replay: a round trains on the ``replay`` most recent pairs (>= 1; ``None``: all).
        repeats: windows per text per episode that form pairs, and per text the most recent
            windows a round trains on (>= 1, :mod:`.repeats`); 0: a text forms pairs only at the
            first window it is ever seen in (the rule of earlier versions; ``seen.jsonl``).
        validation: the share of distinct texts held out of every round to validate it on
            (``[0, 0.9]``, :mod:`.round_check`; ``None`` or 0: rounds are not validated).
        tolerance: a round is rejected when the held-out preference accuracy falls by more than
            this (``[0, 1]``).
    """

    threshold: int = 240
    rounds: int | None = None
    dpo: DpoSettings = field(default_factory=DpoSettings)
    training: Training = "inline"
    pair_rule: PairRule = "hardest"
    pairs_per_step: int | None = 2
    balance: bool = False
    replay: int | None = None
    repeats: int = 4
    validation: float | None = 0.2
    tolerance: float = 0.02

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: the checked values replace the given ones
        set_(self, "threshold", check_int("threshold", self.threshold, minimum=1))
        set_(self, "rounds", check_int("rounds", self.rounds, minimum=0, allow_none=True))
        set_(self, "pairs_per_step", check_int("pairs_per_step", self.pairs_per_step, allow_none=True))
        set_(self, "replay", check_int("replay", self.replay, allow_none=True))
        set_(self, "repeats", check_int("repeats", self.repeats, minimum=0))
        if self.validation is not None:
            set_(self, "validation", check_real("validation", self.validation, minimum=0.0, maximum=0.9))
        set_(self, "tolerance", check_real("tolerance", self.tolerance, minimum=0.0, maximum=1.0))
        if self.training not in ("inline", "background"):
            raise InvalidArgumentError("training", f"must be 'inline' or 'background', got {self.training!r}")
        if self.pair_rule not in ("hardest", "best_vs_rest", "all"):
            raise InvalidArgumentError(
                "pair_rule", f"must be 'hardest', 'best_vs_rest' or 'all', got {self.pair_rule!r}"
            )
        if not isinstance(self.dpo, DpoSettings):
            raise InvalidArgumentError("dpo", f"expected a DpoSettings, got {type(self.dpo).__name__}")
        set_(self, "balance", bool(self.balance))

    def as_json(self) -> dict[str, Any]:
        """The settings as ``loop.json`` records them."""
        return {
            "threshold": self.threshold, "rounds": self.rounds, "training": self.training,
            "pair_rule": self.pair_rule, "pairs_per_step": self.pairs_per_step, "balance": self.balance,
            "replay": self.replay, "repeats": self.repeats,
            "validation": self.validation, "tolerance": self.tolerance,
            "dpo": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.dpo).items()},
        }  # fmt: skip


class DpoLearner:
    """Pairs and DPO rounds for the modules of one L2D (module docstring).

    Args:
        modules: ``{module: LanguageToDistribution}`` (``{"": l2d}`` for a single L2D); they share
            one backend.
        joint: the JointL2D the modules form, or ``None``.
        settings: :class:`DpoLearnerSettings`.
        learning: ``False``: no pairs, no rounds (the run's newest adapter is still loaded).
        train_backend: for modules scoring with a served model, the local backend of the same
            model the rounds train (see :class:`~instructmpc.InstructMPC`).

    Attributes:
        stats: ``pairs_added`` (since construction) and ``adapter_swaps`` (adapters installed
            after a round).
    """

    def __init__(
        self,
        modules: Mapping[str, LanguageToDistribution],
        joint: JointL2D | None,
        settings: DpoLearnerSettings,
        *,
        learning: bool,
        train_backend: TrainableBackend | None,
    ) -> None:
        self.modules = dict(modules)
        self.joint = joint
        self.settings = settings
        self.learning = learning
        self.train_backend = train_backend
        self._served = is_served(next(iter(self.modules.values())).backend)
        if self._served and learning and train_backend is None:
            warnings.warn(
                "the L2D scores with a served model and no train_backend was given: no DPO rounds "
                "(pass train_backend=HFCausalLMBackend(<the same model>) to fine-tune)",
                TrainingFailedWarning,
                stacklevel=3,
            )
        self._run: RunStorage = MemoryRunDir()  # until resume(): an empty run in memory
        self._stores: dict[str, PairStore] = self._run.pair_stores(list(self.modules))
        self._seen: SeenContexts = self._run.seen_contexts()
        self._index = RepeatIndex(settings.repeats)
        self._trainer = BackgroundTrainer()
        self._failed_at: int | None = None  # pairs count when the last round failed
        self.stats = {"pairs_added": 0, "adapter_swaps": 0}

    # -- what the loop reports ------------------------------------------------------------
    @property
    def pairs(self) -> int:
        """Preference pairs in the store (all modules)."""
        return sum(len(s) for s in self._stores.values())

    @property
    def rounds(self) -> list[dict[str, Any]]:
        """Metadata of the finished rounds."""
        return self._run.rounds()

    @property
    def counted_pairs(self) -> int:
        """The pairs ``threshold`` counts: first-window pairs (:mod:`.repeats`; all pairs under
        ``repeats=0``)."""
        return self._index.first_window_pairs

    @property
    def busy(self) -> bool:
        """Whether a background round is running."""
        return self._trainer.busy

    def stored_pairs(self) -> dict[str, list[PreferencePair]]:
        """``{module: pairs}``, oldest first."""
        return {name: s.pairs() for name, s in self._stores.items()}

    # -- the Learner protocol -------------------------------------------------------------
    def resume(self, run: RunStorage) -> int:
        """Open ``loop.json`` in ``run``, take the episode that was not finished back to its start
        (:func:`~instructmpc.loop.resume.discard_unfinished`: its pairs, the seen contexts it added
        and the rounds trained on its pairs are moved to ``run_dir/discarded/``, with an
        :class:`~instructmpc.errors.UnfinishedEpisodeWarning`), open the stores and the seen
        contexts and load the newest remaining adapter; returns the episodes ended. Background
        rounds need ``run`` on disk (the adapter is handed over there; :class:`~instructmpc.InstructMPC`
        checks it)."""
        explicit = None if self.joint is None else self.joint.explicit
        run.open_loop(self.modules, self.settings.as_json(), explicit)
        self._run = run
        discard = run.discard_unfinished(list(self.modules))
        if not discard.empty:
            warnings.warn(
                f"{run.path}: episode {discard.episodes} was not finished; {discard.describe()} (replaying it "
                "starts from the state it started with)",
                UnfinishedEpisodeWarning,
                stacklevel=3,
            )
        self._stores = run.pair_stores(list(self.modules))
        self._seen = run.seen_contexts()
        self._index.rebuild({name: s.pairs() for name, s in self._stores.items()})
        self._restore_adapter(dropped=bool(discard.rounds))
        return run.episodes

    def before_act(self) -> None:
        """Install a background round's adapter if it has finished (and start the next if due)."""
        self._poll_background()

    def forecast(self, step: StepRecord, forecast: Forecast) -> Forecast:
        """Unchanged: DPO changes the model, not the forecast."""
        return forecast

    def observe(self, w: NDArray[np.float64], revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Pairs from the completed windows; a round if due. Returns the pairs added."""
        return self._add_pairs(revealed, episode) if self.learning else 0

    def end_episode(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        """Pairs from the episode's last, shorter windows; records ``episode + 1`` episodes."""
        added = self._add_pairs(revealed, episode) if self.learning else 0
        self._run.set_episodes(episode + 1)
        return added

    def close(self, wait: bool) -> None:
        """With ``wait``: wait for a background round and install its adapter (no new round)."""
        if wait:
            self._trainer.join()
            self._poll_background(start_next=False)

    # -- pairs ----------------------------------------------------------------------------
    def _add_pairs(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        if self.settings.repeats == 0:
            return self._add_first_seen_pairs(revealed, episode)
        new: dict[str, list[PreferencePair]] = {name: [] for name in self.modules}
        for r in revealed:
            if not self._index.admits(r.step.context, episode, r.step.t):
                continue
            for name, pairs in self._pairs_for(r, episode).items():
                new[name] += self._index.record(name, pairs)
        added = self._store_new(new)
        if added:
            self._maybe_train()
        return added

    def _add_first_seen_pairs(self, revealed: Sequence[RevealedWindow], episode: int) -> int:
        """``repeats=0``: a context forms pairs at the first window it is ever revealed in."""
        new: dict[str, list[PreferencePair]] = {name: [] for name in self.modules}
        new_seen: list[str] = []
        for r in revealed:
            context = r.step.context
            if context in self._seen or context in new_seen:
                continue
            new_seen.append(context)
            for name, pairs in self._pairs_for(r, episode).items():
                new[name] += self._index.record(name, pairs)
        added = self._store_new(new)
        if new_seen:  # after the pairs: a crash in between forms them again (the store de-duplicates)
            self._seen.add(new_seen)
        if added:
            self._maybe_train()
        return added

    def _store_new(self, new: Mapping[str, Sequence[PreferencePair]]) -> int:
        """Durably append each module's new pairs (one batch per module); returns how many."""
        added = 0
        for name, pairs in new.items():
            if pairs:
                added += self._stores[name].append(pairs)
        self.stats["pairs_added"] += added
        return added

    def _pairs_for(self, r: RevealedWindow, episode: int) -> dict[str, list[PreferencePair]]:
        step, window, comps = r.step, r.window, r.components
        s = self.settings
        kw: dict[str, Any] = {"strategy": s.pair_rule, "max_pairs": s.pairs_per_step, "episode": episode, "t": step.t}
        if self.joint is None:
            m = self.modules[""]
            return {
                "": preference_pairs(
                    step.context, window, m.names, step.trajectories[""], probabilities=step.probabilities[""], **kw
                )
            }
        out: dict[str, list[PreferencePair]] = {}
        h = len(window)
        shape = self.joint.shape
        d = np.sqrt(np.einsum("skn->s", (step.joint[:, :h] - window[None]) ** 2))
        best = np.unravel_index(int(np.argmin(d)), shape)
        for i, (name, m) in enumerate(self.modules.items()):
            if all(name in c for c in comps):
                win = np.stack([c[name] for c in comps])
                traj = step.trajectories[name]
            else:  # the module's alternatives, the other modules held at their best scenario
                win = window
                idx = [slice(None) if jj == i else int(b) for jj, b in enumerate(best)]
                traj = step.joint.reshape(*shape, *step.joint.shape[1:])[tuple(idx)]
            out[name] = preference_pairs(step.context, win, m.names, traj, probabilities=step.probabilities[name], **kw)
        return out

    # -- rounds ---------------------------------------------------------------------------
    def _training_modules(self) -> dict[str, LanguageToDistribution]:
        """The modules DPO trains: the live ones, or views on ``train_backend`` (served L2D)."""
        if not self._served:
            return self.modules
        if self.train_backend is None:  # _due() starts no round without one
            raise LoopStateError("train_backend", "a served L2D's round needs the local copy to train")
        local = cast(ScoringBackend, self.train_backend)  # a trainable backend scores too
        return {name: m.with_backend(local) for name, m in self.modules.items()}

    def _install_adapter(self, path: Path) -> None:
        """Put a finished round's adapter where scoring happens (the live model, or the server)."""
        from ..l2d.adapters import install_adapter

        l2ds: list[LanguageToDistribution | JointL2D] = [
            *self.modules.values(),
            *([] if self.joint is None else [self.joint]),
        ]
        if install_adapter(l2ds, path, train_backend=self.train_backend if self._served else None) == "local":
            self._served = False

    def _due(self) -> bool:
        s = self.settings
        if not self.learning or self._trainer.busy or (self._served and self.train_backend is None):
            return False
        done = len(self.rounds)
        if s.rounds is not None and done >= s.rounds:
            return False
        counted = self.counted_pairs
        if self._failed_at is not None and counted < self._failed_at + s.threshold:
            return False
        return counted >= s.threshold * (done + 1)

    def _maybe_train(self) -> None:
        if not self._due():
            return
        s = self.settings
        r = len(self.rounds) + 1
        kw: dict[str, Any] = {
            "round_index": r, "replay": s.replay, "balance": s.balance, "pairs_total": self.pairs,
            "per_text": s.repeats or None, "counted_pairs": self.counted_pairs,
            "validation": s.validation, "tolerance": s.tolerance,
            "adapter_dir": self._run.adapter_dir(r),
        }  # fmt: skip
        if s.training == "background":
            self._trainer.start(self._training_modules(), self._stores, s.dpo, **kw)
            return
        try:
            res = run_round(self._training_modules(), self._stores, s.dpo, **kw)
        except (KeyboardInterrupt, SystemExit, MemoryError):
            raise
        except InvalidArgumentError:
            raise
        except Exception as exc:  # a failed round must not stop control; the pairs stay stored
            self._round_failed(exc)
            return
        self._round_done(res, swap=self._served)

    def _round_failed(self, exc: BaseException) -> None:
        self._failed_at = self.counted_pairs
        warnings.warn(
            f"DPO round {len(self.rounds) + 1} failed ({type(exc).__name__}: {exc}); control goes on with the "
            f"previous adapter, the {self.pairs} pairs are kept, the next attempt after "
            f"{self.settings.threshold} more counted pairs",
            TrainingFailedWarning,
            stacklevel=3,
        )

    def _round_done(self, res: RoundResult, *, swap: bool) -> None:
        self._run.add_round(
            {
                "round": res.round_index,
                "pairs_in_store": self.pairs,
                "counted_pairs": self.counted_pairs,
                "seconds": res.seconds,
                "metrics": res.metrics,
                "validation": None if res.check is None else res.check.as_json(),
            }
        )
        if swap and res.adapter is not None:
            self._install_adapter(res.adapter)
            self.stats["adapter_swaps"] += 1
        for m in self.modules.values():
            m.clear_cache()
        self._failed_at = None

    def _poll_background(self, start_next: bool = True) -> None:
        res, err = self._trainer.poll()
        if err is not None:
            self._round_failed(err)
        elif res is not None:
            self._round_done(res, swap=True)
            if start_next:  # pairs that arrived during the round may already make the next one due
                self._maybe_train()

    def _restore_adapter(self, dropped: bool = False) -> None:
        """On reopening a run directory: load the newest complete adapter. ``dropped``: rounds
        were discarded; if none is left the model goes back to its base weights (a model of this
        process may hold a discarded round's adapter)."""
        rounds = self._run.rounds()
        if not rounds:
            if dropped:  # a model of this process may hold a discarded round's adapter
                base_weights(self.modules.values(), served=self._served, where=self._run.path)
            return
        if self._served and self.train_backend is None:
            warnings.warn(
                f"{self._run.path} holds {len(rounds)} DPO round(s) but the served L2D has no train_backend: "
                "scoring with the server's model as it is",
                TrainingFailedWarning,
                stacklevel=4,
            )
            return
        adapter = self._run.adapter_dir(len(rounds))
        if adapter is None:  # in memory: no adapter directories (the rounds tuned the live model)
            return
        self._install_adapter(adapter)
        for m in self.modules.values():
            m.clear_cache()
