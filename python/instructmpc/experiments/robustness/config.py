"""Settings of the robustness harness."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from ...errors import InvalidArgumentError, check_int, check_real
from .cases import CASES, check_cases

__all__ = ["APPS", "RobustnessConfig"]

#: The applications the harness runs, in the order of the outputs.
APPS: tuple[str, ...] = ("robot", "energy")


@dataclass(frozen=True)
class RobustnessConfig:
    """What one run measures (defaults: the committed run of ``docs/results-robustness.md``).

    Attributes:
        apps: applications, out of :data:`APPS`.
        cases: text cases, out of :data:`~.cases.CASES`.
        robot_warmup, robot_eval: robot episodes before the evaluation (the gate learns through
            them; warm-up episode ``e`` is the robot experiment's warm-up episode ``e``) and
            evaluation episodes (the robot experiment's evaluation episodes ``0 ..``).
        robot_T: steps per robot episode.
        energy_warmup, energy_eval: energy days before the evaluation and evaluation days (the
            first ``energy_warmup + energy_eval`` experiment days of the energy experiment's
            default configuration, in calendar order).
        lam0: the trust gate's start value λ_0 (both applications).
        seed: the robot experiment's seed (its episodes and texts).
        model: ``None`` (the bundled SmolLM2-135M-Instruct) or a local checkpoint path.
    """

    apps: tuple[str, ...] = APPS
    cases: tuple[str, ...] = CASES
    robot_warmup: int = 4
    robot_eval: int = 4
    robot_T: int = 240
    energy_warmup: int = 30
    energy_eval: int = 30
    lam0: float = 1.0
    seed: int = 0
    model: str | None = None

    def __post_init__(self) -> None:
        apps = tuple(self.apps)
        if not apps or any(a not in APPS for a in apps) or len(set(apps)) != len(apps):
            raise InvalidArgumentError("apps", f"expected distinct apps out of {', '.join(APPS)}; got {list(apps)}")
        object.__setattr__(self, "apps", apps)
        object.__setattr__(self, "cases", check_cases(self.cases))
        for name in ("robot_warmup", "energy_warmup"):
            check_int(name, getattr(self, name), minimum=0)
        for name in ("robot_eval", "energy_eval", "seed"):
            check_int(name, getattr(self, name), minimum=1 if name != "seed" else 0)
        check_int("robot_T", self.robot_T, minimum=10)  # at least the robot's horizon
        check_real("lam0", self.lam0, minimum=0.0, maximum=1.0)

    @classmethod
    def quick(cls, **overrides: Any) -> RobustnessConfig:
        """The test size: robot 1 + 1 episodes of 60 steps, energy 2 + 2 days."""
        base = cls(robot_warmup=1, robot_eval=1, robot_T=60, energy_warmup=2, energy_eval=2)
        return replace(base, **overrides)

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict of every field."""
        d = asdict(self)
        d["apps"], d["cases"] = list(self.apps), list(self.cases)
        return d
