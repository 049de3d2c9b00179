"""Settings of the operator console (one frozen dataclass, validated on construction) and the
default run directory."""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..errors import InvalidArgumentError, check_int, check_real
from ..finetune.dpo import DpoSettings

__all__ = [
    "APPS",
    "DATA_ENV",
    "DEFAULT_RUN_DIR_RULE",
    "MAX_INSTRUCTION_CHARS",
    "MAX_INSTRUCTION_STEPS",
    "ConsoleConfig",
    "default_run_dir",
    "is_loopback",
]

#: Longest instruction accepted by ``POST /api/instruction`` (characters, before sanitizing).
#: Longer ones get HTTP 413; the page's text box enforces the same limit.
MAX_INSTRUCTION_CHARS = 500
#: Most steps one instruction may apply for (``steps`` of ``POST /api/instruction``): an hour at
#: the default 4 steps/s. Larger counts get HTTP 422.
MAX_INSTRUCTION_STEPS = 14_400
#: Plants the console can drive.
APPS: tuple[str, ...] = ("robot",)
#: Environment variable naming instructmpc's user data directory (the console's default run
#: directory is ``console-run`` inside it).
DATA_ENV = "INSTRUCTMPC_DATA"
#: How the default run directory is found, in words (the CLI help and the docs say the same).
DEFAULT_RUN_DIR_RULE = (
    "$INSTRUCTMPC_DATA/console-run, else $XDG_DATA_HOME/instructmpc/console-run, "
    "else ~/.local/share/instructmpc/console-run"
)


def default_run_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The console's default run directory, in the user data directory (never in a checkout).

    ``$INSTRUCTMPC_DATA/console-run`` if that variable is set, else
    ``$XDG_DATA_HOME/instructmpc/console-run`` if ``XDG_DATA_HOME`` is an absolute path, else
    ``~/.local/share/instructmpc/console-run``. Empty variables count as unset.

    Args:
        environ: the environment to read (``None``: ``os.environ``).
    """
    env = os.environ if environ is None else environ
    data = env.get(DATA_ENV)
    if data:
        return Path(data).expanduser() / "console-run"
    xdg = env.get("XDG_DATA_HOME")
    # the XDG base-directory spec: a relative path in XDG_DATA_HOME is invalid and ignored
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".local" / "share"
    return base / "instructmpc" / "console-run"


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IP literal or ``localhost``) names only this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ConsoleConfig:
    """What ``instructmpc console`` serves and how it runs the loop.

    Attributes:
        host: address to bind (default loopback only; the console has no authentication).
        port: TCP port.
        app: plant to drive (only ``"robot"``).
        model: ``None`` (bundled SmolLM2-135M) or a local checkpoint / ``.gguf`` path.
        run_dir: the closed loop's run directory (pairs, adapters, state; reopening resumes)
            plus the console's own ``console.json`` (episode costs, instruction history);
            default :func:`default_run_dir`, read when the config is built.
        steps_per_second: initial control rate (steps/s), changeable at run time.
        seed: wind seed of the first episode (episode ``e`` uses ``[seed, e]``); ``None`` draws
            one from the OS.
        threshold: new preference pairs per DPO round.
        horizon: MPC / scenario horizon k (steps).
        T: steps per episode (>= 26 + horizon); the episode restarts with a new wind seed after
            ``T`` steps.
        training: ``"background"`` (DPO rounds in a worker thread; control keeps the previous
            adapter meanwhile) or ``"inline"``.
        dpo: LoRA / DPO settings of one round.
        max_rounds: stop fine-tuning after this many DPO rounds (``None``: a round every
            ``threshold`` new pairs for as long as the console runs).
        max_instruction_chars: instruction length limit (characters).
        max_instruction_steps: most steps one instruction may apply for (``steps`` of
            ``POST /api/instruction``; the default is ``horizon``).
        instruction_rate: sustained POST requests per second allowed per client address.
        instruction_burst: POST requests a client may send at once before being limited.
        max_subscribers: simultaneous event streams (``GET /api/events``).
        history_size: instructions kept in the history.
        history_episodes: simulated episodes the scenario library is estimated from.
        min_rate, max_rate: bounds of ``steps_per_second`` (steps/s).
        allowed_hosts: ``Host`` header values accepted; ``None`` derives them from ``host``
            (loopback names when bound to loopback, which blocks DNS-rebinding pages; any
            otherwise).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    app: str = "robot"
    model: str | None = None
    run_dir: str = field(default_factory=lambda: str(default_run_dir()))
    steps_per_second: float = 4.0
    seed: int | None = None
    threshold: int = 240
    horizon: int = 10
    T: int = 240
    training: Literal["background", "inline"] = "background"
    dpo: DpoSettings = field(default_factory=DpoSettings)
    max_rounds: int | None = None
    max_instruction_chars: int = MAX_INSTRUCTION_CHARS
    max_instruction_steps: int = MAX_INSTRUCTION_STEPS
    instruction_rate: float = 5.0
    instruction_burst: int = 20
    max_subscribers: int = 16
    history_size: int = 50
    history_episodes: int = 200
    min_rate: float = 0.2
    max_rate: float = 50.0
    allowed_hosts: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise InvalidArgumentError("host", f"must be a non-empty string, got {self.host!r}")
        check_int("port", self.port, minimum=0, maximum=65535)
        if self.app not in APPS:
            raise InvalidArgumentError("app", f"must be one of {APPS}, got {self.app!r}")
        if self.training not in ("background", "inline"):
            raise InvalidArgumentError("training", f"must be 'background' or 'inline', got {self.training!r}")
        for name in (
            "threshold",
            "horizon",
            "T",
            "max_instruction_chars",
            "max_instruction_steps",
            "instruction_burst",
            "max_subscribers",
            "history_size",
            "history_episodes",
        ):
            check_int(name, getattr(self, name))
        if self.horizon > self.max_instruction_steps:  # the default count must be a valid one
            raise InvalidArgumentError(
                "max_instruction_steps", f"must be >= horizon = {self.horizon}, got {self.max_instruction_steps}"
            )
        if self.horizon > self.T:
            raise InvalidArgumentError("horizon", f"must be <= T = {self.T}, got {self.horizon}")
        # the scenario library is estimated from windows w_{t..t+k-1} of history episodes, so
        # its gust scenarios exist only if gust steps (the first two: 20 and 25) start windows
        if 26 + self.horizon > self.T:
            raise InvalidArgumentError(
                "T", f"must be >= {26 + self.horizon} (gust steps 20 and 25 plus the horizon), got {self.T}"
            )
        if self.history_episodes < 50:
            raise InvalidArgumentError(
                "history_episodes", f"must be >= 50 (every gust direction needs examples), got {self.history_episodes}"
            )
        check_real("max_rate", self.max_rate, minimum=0.0, strict_minimum=True)
        check_real("min_rate", self.min_rate, minimum=0.0, strict_minimum=True, maximum=self.max_rate)
        check_real("steps_per_second", self.steps_per_second, minimum=self.min_rate, maximum=self.max_rate)
        check_real("instruction_rate", self.instruction_rate, minimum=0.0, strict_minimum=True)
        check_int("max_rounds", self.max_rounds, minimum=0, allow_none=True)
        if not isinstance(self.dpo, DpoSettings):
            raise InvalidArgumentError("dpo", f"expected a DpoSettings, got {type(self.dpo).__name__}")
        check_int("seed", self.seed, minimum=0, allow_none=True)

    def hosts(self) -> tuple[str, ...]:
        """The accepted ``Host`` header names (see ``allowed_hosts``)."""
        if self.allowed_hosts is not None:
            return self.allowed_hosts
        if is_loopback(self.host):
            return ("127.0.0.1", "localhost", "::1", "[::1]")
        return ("*",)
