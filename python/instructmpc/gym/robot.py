"""``instructmpc/RobotWind-v0``: the robot-tracking application as a Gymnasium environment.

One episode is one episode of the robot experiment (:class:`~instructmpc.experiments.robot.RobotExperiment`):
``reset(seed=s, options={"episode": e})`` draws the wind and the scripted contexts from
``numpy.random.default_rng([s, e])`` exactly as ``RobotExperiment.episode(e)`` does under
``RobotExperimentConfig(seed=s)``, so a policy stepped here meets the runner's episode ``(s, e)``
and earns minus the runner's episode cost (``docs/gym.md``).

Units and shapes (the plant of :mod:`instructmpc.envs.robot`, one step = ``dt`` = 0.2 time units):

- observation ``{"state": (4,) float64 [p - y (m, 2), v (m per time unit, 2)], "step": int in
  0..T, "context": str}``; ``context`` is the context of the step about to be taken (the
  announcement of a gust, a held calm report, a distractor).
- action ``(2,) float64``: the acceleration ``u`` (m per time unit², east and north), in
  ``[-ACTION_BOUND, ACTION_BOUND]`` per axis (finite values outside are clipped; see
  :func:`~instructmpc.gym.spaces.check_action`).
- reward ``-(x'Qx + u'Ru)`` of the step; the last step also carries ``-x_T'Px_T`` (``P``: the
  MPC's terminal cost, the DARE solution), so an episode's rewards sum to minus the runner's
  :func:`~instructmpc.experiments.robot.runner.quadratic_cost`.
- ``info`` after a step: ``w`` ``(4,)`` the disturbance that acted in that step (revealed only
  now: ``loop.observe(info["w"])``), ``wind`` ``(2,)``, ``gust`` (the compass octant or
  ``"calm"``), ``stage_cost``, ``clipped``, and on the last step ``terminal_cost``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .._core import LqMpc
from ..envs.robot import RobotEpisode, RobotTracking
from ..errors import InvalidArgumentError, check_bool, check_int
from ..experiments.robot.config import RobotExperimentConfig
from ..experiments.robot.texts import TRAIN_FAMILIES, RobotContextGenerator
from .spaces import check_action, clean_context, context_space

__all__ = ["ACTION_BOUND", "WARMUP_OFFSET", "RobotWindEnv"]

#: Per-axis bound of the acceleration (m per time unit²). The experiments' inputs stay far inside:
#: classic MPC reaches |u| ≈ 42 against the strongest gusts, the oracle ≈ 13 (measured over 100
#: episodes in ``tests/apps/test_gym.py``), so clipping never touches a runner's input.
ACTION_BOUND = 200.0
#: ``RobotExperiment.episode(e, warmup=True)`` seeds ``[seed, WARMUP_OFFSET + e]``.
WARMUP_OFFSET = 100_000
_OPTIONS = frozenset({"episode", "warmup", "contexts"})


class RobotWindEnv(gym.Env[dict[str, Any], NDArray[np.float64]]):
    """The robot under wind gusts, with the operator's context at each step.

    Args:
        config: the robot experiment's settings; used here: ``seed`` (the default seed), ``T``,
            ``horizon`` (the MPC whose terminal cost ends an episode), ``lead_steps`` and
            ``distractor_prob`` (the context generator).
        families: paraphrase families of the generated contexts (the runner's evaluation
            episodes use the training families; ``("push", "station")`` are the held-out ones).

    ``reset(seed=None, options=None)`` options (all optional):

    - ``"episode"``: the runner's episode index ``e >= 0`` (default: the one after the previous
      episode, 0 after a seeded reset);
    - ``"warmup"``: ``True`` for the runner's warm-up episode ``e`` (seeded ``[s, 100000 + e]``);
    - ``"contexts"``: ``T`` strings that replace the generated contexts (a person's reports),
      cleaned into the context space (:func:`~instructmpc.gym.spaces.clean_context`).

    A ``seed`` given to ``reset`` becomes the episode seed ``s``; without one the previous seed
    stays (first: ``config.seed``).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (gymnasium's class attribute)

    def __init__(self, config: RobotExperimentConfig | None = None, families: Sequence[str] = TRAIN_FAMILIES) -> None:
        cfg = RobotExperimentConfig() if config is None else config
        if not isinstance(cfg, RobotExperimentConfig):
            raise InvalidArgumentError("config", f"expected a RobotExperimentConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.plant = RobotTracking(T=cfg.T)
        self.generator = RobotContextGenerator(
            families=tuple(families), lead_steps=cfg.lead_steps, distractor_prob=cfg.distractor_prob
        )
        self.P = np.asarray(LqMpc(self.plant.A, self.plant.B, self.plant.Q, self.plant.R, cfg.horizon).P)
        self._box = spaces.Box(-ACTION_BOUND, ACTION_BOUND, shape=(2,), dtype=np.float64)
        self.action_space = self._box
        self.observation_space = spaces.Dict(
            {
                "state": spaces.Box(-self.state_bound(), self.state_bound(), dtype=np.float64),
                "step": spaces.Discrete(cfg.T + 1),
                "context": context_space(),
            }
        )
        self._seed = cfg.seed
        self._next_episode = 0
        self._episode: RobotEpisode | None = None
        self._contexts: list[str] = []
        self._x = self.plant.x0()
        self._t = 0

    def state_bound(self) -> NDArray[np.float64]:
        """``(4,)`` bounds of ``|x|`` no episode can pass, whatever the actions in the box:
        each step adds at most ``dt (ACTION_BOUND + gust_bound)`` to a speed and
        ``dt |v| + max |y_{t+1} - y_t|`` to a position error."""
        p, T = self.plant, self.plant.T
        y = p.path()
        dy = float(np.abs(np.diff(y, axis=0)).max())
        dv = p.dt * (ACTION_BOUND + max(p.gust_bound, p.noise_bound))
        v_max = T * dv
        p_max = p.dt * dv * T * (T - 1) / 2 + T * dy
        return np.array([p_max, p_max, v_max, v_max]) * 1.01  # a margin for round-off

    @property
    def episode(self) -> RobotEpisode:
        """The current episode's wind and disturbances: privileged (the oracle baseline and
        tests read it; a policy that does cheats)."""
        if self._episode is None:
            raise InvalidArgumentError(None, "no episode yet: call reset()")
        return self._episode

    @property
    def contexts(self) -> list[str]:
        """The current episode's ``T`` contexts (a copy; privileged like :attr:`episode`)."""
        return list(self._contexts)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start the runner's episode ``(seed, options["episode"])``; see the class docstring.

        Raises:
            InvalidArgumentError: an unknown option, a negative or non-int episode, contexts
                that are not ``T`` strings.
        """
        super().reset(seed=seed)
        opts = {} if options is None else options
        if not isinstance(opts, dict) or set(opts) - _OPTIONS:
            raise InvalidArgumentError("options", f"expected a dict with keys among {sorted(_OPTIONS)}, got {opts!r}")
        if seed is not None:
            self._seed = int(seed)
            self._next_episode = 0
        e = check_int("options['episode']", opts.get("episode", self._next_episode), minimum=0)
        assert e is not None
        warmup = check_bool("options['warmup']", opts.get("warmup", False))
        rng = np.random.default_rng([self._seed, (WARMUP_OFFSET if warmup else 0) + e])
        ep = self.plant.episode(rng)
        contexts = self.generator.contexts(ep, rng)
        if "contexts" in opts:
            given = opts["contexts"]
            if isinstance(given, str) or not isinstance(given, Sequence) or len(given) != self.plant.T:
                raise InvalidArgumentError("options['contexts']", f"expected a sequence of {self.plant.T} str")
            contexts = list(given)
        self._contexts = [clean_context(c, "options['contexts']") for c in contexts]
        self._episode, self._next_episode = ep, e + 1
        self._x, self._t = self.plant.x0(), 0
        return self._obs(), {"seed": self._seed, "episode": e, "warmup": warmup}

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Apply ``u`` for one step; see the module docstring for reward and ``info``.

        Raises:
            InvalidArgumentError: before :meth:`reset` or after the episode's last step; an
                action that is not real numbers.
            ShapeError, NonFiniteError: an action not of shape ``(2,)``, or NaN/inf in it.
        """
        ep = self._episode
        if ep is None or self._t >= self.plant.T:
            raise InvalidArgumentError(None, "step() needs a running episode: call reset()")
        u, clipped = check_action(action, self._box)
        x, t = self._x, self._t
        w = ep.w[t]
        stage = self.plant.stage_cost(x, u)
        self._x = self.plant.step(x, u, w)
        self._t = t + 1
        terminated = self._t == self.plant.T
        info: dict[str, Any] = {
            "w": w.copy(),
            "wind": ep.wind[t].copy(),
            "gust": ep.labels[t],
            "stage_cost": stage,
            "clipped": clipped,
        }
        reward = -stage
        if terminated:
            info["terminal_cost"] = float(self._x @ self.P @ self._x)
            reward -= info["terminal_cost"]
        return self._obs(), reward, terminated, False, info

    def _obs(self) -> dict[str, Any]:
        t = self._t
        # after the last step there is no next context: the last one stays (it is never acted on)
        ctx = self._contexts[min(t, len(self._contexts) - 1)]
        return {"state": self._x.copy(), "step": t, "context": ctx}
