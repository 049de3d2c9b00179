"""Settings of the robot experiment."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from ...errors import InvalidArgumentError, check_int, check_real
from ...finetune.dpo import DpoSettings

__all__ = ["CALIBRATION_CONTEXTS", "RobotExperimentConfig"]

#: Content-free contexts for contextual calibration (the model's bias with no information).
CALIBRATION_CONTEXTS: tuple[str, ...] = ("N/A", "", "Nothing to report.")


@dataclass(frozen=True)
class RobotExperimentConfig:
    """Settings of the robot experiment (defaults: the full run of ``docs/results-robot.md``).

    Attributes:
        episodes: evaluation episodes per method (same seeds for every method).
        seed: master seed; episode ``e`` uses ``default_rng([seed, e])``.
        T: steps per episode.
        horizon: MPC / scenario horizon k.
        scenario_set: ``"factored"`` (direction × timing × strength, three L2D modules) or
            ``"direction"`` (the paper's: one scenario per direction, "the gust hits now").
        calibration: contextual calibration of the L2D (content-free contexts) for
            ``instructmpc``; the ``zero_shot`` row is always the paper's uncalibrated template and
            ``zero_shot_calibrated`` is reported beside it.
        threshold: new preference pairs per DPO round (the paper: 240).
        dpo_rounds: maximum number of DPO rounds (``None``: a round every ``threshold`` pairs for
            the whole run).
        max_warmup_episodes: closed-loop training episodes (fresh seeds) run before the
            evaluation episodes.
        pairs_per_step: pairs per revealed step and module (the closest scenario against the
            ones the model ranked highest among the worse).
        balance: class-balance each round's pairs over the chosen scenario.
        repeats: the loop's rule for texts that repeat (``im.InstructMPC(repeats=...)``): 0, the
            committed run's, forms pairs at the first window a text is ever seen in.
        validation: the share of store texts each DPO round is validated on (``None``, the committed
            run's: rounds are not validated; ``im.InstructMPC(validation=...)``).
        history_episodes: simulated historical episodes the scenario library is estimated from.
        heldout_episodes: episodes of the held-out (and of the training) paraphrase families
            used to measure p(true scenario) and accuracy before and after each round.
        lead_steps: gusts are announced this many steps ahead.
        distractor_prob: probability of an irrelevant sentence in a context.
        model: ``None`` (bundled SmolLM2-135M-Instruct), a local checkpoint path or a served
            model's URL.
        batch_size: contexts per forward pass.
        dpo: settings of one DPO round.
        ogd_components: principal components of the model's last hidden state in the affine
            head's features (``instructmpc_ogd``).
        ogd_basis_episodes: historical episodes whose contexts fix the principal components and
            the gradient bound G of the head's step size (fresh seeds, before any evaluation).
        ogd_radius_scale: the head's parameter ball has radius ``ogd_radius_scale · ‖Θ_0‖``.
        gate_lam0: start value of the trust gate's λ in the gated rows (``zero_shot_gated``,
            ``instructmpc_gated``; :class:`~instructmpc.TrustGate`), in [0, 1].
        gate_step: the gate's step rule, ``"adaptive"`` or ``"paper"``; ``instructmpc_ogd`` keeps
            the paper's step and ``instructmpc_ogd_adaptive`` uses the adaptive one.
        full: every method (``instructmpc robot --full``); ``False`` (``make demo``) leaves out the
            affine heads (``instructmpc_ogd``, ``instructmpc_ogd_adaptive``), the rows whose
            features, chains and regret replays cost most of the run's time besides the loop.
    """

    episodes: int = 20
    seed: int = 0
    T: int = 240
    horizon: int = 10
    scenario_set: str = "factored"
    calibration: bool = True
    threshold: int = 240
    dpo_rounds: int | None = 3
    max_warmup_episodes: int = 8
    pairs_per_step: int = 2
    balance: bool = True
    repeats: int = 0
    validation: float | None = None
    history_episodes: int = 200
    heldout_episodes: int = 2
    lead_steps: int = 1
    distractor_prob: float = 0.3
    model: str | None = None
    batch_size: int = 16
    dpo: DpoSettings = field(default_factory=DpoSettings)
    ogd_components: int = 32
    ogd_basis_episodes: int = 4
    ogd_radius_scale: float = 2.0
    gate_lam0: float = 1.0
    gate_step: str = "adaptive"
    full: bool = False

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "T",
            "horizon",
            "threshold",
            "pairs_per_step",
            "history_episodes",
            "batch_size",
            "ogd_components",
            "ogd_basis_episodes",
        ):
            check_int(name, getattr(self, name))
        for name in ("max_warmup_episodes", "heldout_episodes", "lead_steps", "repeats"):
            check_int(name, getattr(self, name), minimum=0)
        check_int("dpo_rounds", self.dpo_rounds, minimum=0, allow_none=True)
        if self.horizon > self.T:
            raise InvalidArgumentError("horizon", f"must be <= T = {self.T}, got {self.horizon}")
        if self.scenario_set not in ("factored", "direction"):
            raise InvalidArgumentError("scenario_set", f"must be 'factored' or 'direction', got {self.scenario_set!r}")
        if self.validation is not None:
            check_real("validation", self.validation, minimum=0.0, maximum=0.9)
        check_real("ogd_radius_scale", self.ogd_radius_scale, minimum=1.0)  # >= 1: the ball holds Θ_0
        check_real("distractor_prob", self.distractor_prob, minimum=0.0, maximum=1.0)
        check_real("gate_lam0", self.gate_lam0, minimum=0.0, maximum=1.0)
        if self.gate_step not in ("adaptive", "paper"):
            raise InvalidArgumentError("gate_step", f"must be 'adaptive' or 'paper', got {self.gate_step!r}")

    @classmethod
    def quick(cls, **overrides: Any) -> RobotExperimentConfig:
        """A tiny configuration for tests and smoke runs (a few episodes, small DPO rounds)."""
        base = cls(
            episodes=2,
            T=60,
            threshold=16,
            dpo_rounds=1,
            max_warmup_episodes=1,
            history_episodes=100,
            heldout_episodes=1,
            dpo=DpoSettings(max_steps=3, batch_size=4),
            ogd_components=4,
            ogd_basis_episodes=1,
        )
        return replace(base, **overrides)

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (what ``state.json`` compares on ``--resume``)."""
        d = asdict(self)
        d["dpo"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d["dpo"].items()}
        return d
