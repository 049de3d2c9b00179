"""``instructmpc console``: serve the operator console with uvicorn.

Ctrl-C (SIGINT) or SIGTERM: the event streams end at once (so uvicorn does not wait on them),
uvicorn drains the other requests, the app's lifespan stops the driver and the loop's
``close()`` runs; a second Ctrl-C forces the exit, and the driver is still stopped here.
"""

from __future__ import annotations

import argparse
import sys
from types import FrameType
from typing import Any

from .config import APPS, DEFAULT_RUN_DIR_RULE, ConsoleConfig, is_loopback

__all__ = ["register", "serve"]


def serve(config: ConsoleConfig, *, log_level: str = "info") -> int:
    """Runs the console until interrupted; returns the exit code (0 after a clean stop)."""
    import uvicorn

    from .app import create_app

    app = create_app(config)
    broadcaster = app.state.broadcaster
    driver = app.state.driver

    class _Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            broadcaster.close()  # end the SSE streams first: they never finish by themselves
            super().handle_exit(sig, frame)

    if not is_loopback(config.host):
        print(
            f"warning: binding to {config.host}: anyone who can reach this address can steer the loop "
            "(the console has no authentication)",
            file=sys.stderr,
            flush=True,
        )
    url_host = f"[{config.host}]" if ":" in config.host else config.host
    print(
        f"instructmpc console: http://{url_host}:{config.port}/  (run dir {config.run_dir}; Ctrl-C stops)", flush=True
    )
    server = _Server(
        uvicorn.Config(
            app, host=config.host, port=config.port, log_level=log_level, lifespan="on", timeout_graceful_shutdown=5
        )
    )
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises the captured SIGINT after its clean shutdown
        pass
    finally:
        driver.stop()
    state = driver.state()
    print(
        f"console stopped at episode {state['episode']} step {state['t']}; "
        f"pairs {state['pairs']}, DPO rounds {state['rounds']}",
        flush=True,
    )
    return 1 if state["status"] == "error" else 0


def _run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from ..errors import require_extra
    from ..finetune.dpo import DpoSettings

    # one line naming the missing extra, before a server starts whose driver would fail later
    for module, extra in (("starlette", "console"), ("uvicorn", "console"), ("torch", "llm")):
        require_extra(module, extra)

    dpo = DpoSettings() if args.dpo_steps is None else replace(DpoSettings(), max_steps=args.dpo_steps)
    # no --run-dir: the config's own default (the user data directory, read from the
    # environment now, not when the parser was built)
    where = {} if args.run_dir is None else {"run_dir": args.run_dir}
    cfg = ConsoleConfig(
        host=args.host,
        port=args.port,
        app=args.app,
        model=args.model,
        **where,
        steps_per_second=args.rate,
        seed=args.seed,
        threshold=args.threshold,
        training=args.training,
        dpo=dpo,
        max_rounds=args.max_rounds,
    )
    return serve(cfg, log_level=args.log_level)


def register(subparsers: Any) -> None:
    """Adds the ``console`` subcommand to an ``argparse`` subparsers object."""
    d = ConsoleConfig()
    p = subparsers.add_parser("console", help="live operator console: a web page that steers the robot closed loop")
    p.add_argument("--host", default=d.host, help=f"address to bind (default {d.host}: this machine only)")
    p.add_argument("--port", type=int, default=d.port, help=f"TCP port (default {d.port})")
    p.add_argument("--app", choices=APPS, default=d.app, help="plant to drive")
    p.add_argument(
        "--model", default=None, help="local Hugging Face checkpoint or .gguf (default: bundled SmolLM2-135M)"
    )
    p.add_argument(
        "--run-dir",
        default=None,
        help=(
            "the loop's run directory; reopening resumes "
            f"(default {DEFAULT_RUN_DIR_RULE}; here {d.run_dir.replace('%', '%%')})"
        ),
    )
    p.add_argument(
        "--rate",
        type=float,
        default=d.steps_per_second,
        help=f"initial control rate, steps/s (default {d.steps_per_second})",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="wind seed of the first episode (default: random, or the saved one)"
    )
    p.add_argument(
        "--threshold", type=int, default=d.threshold, help=f"new pairs per DPO round (default {d.threshold})"
    )
    p.add_argument("--training", choices=("background", "inline"), default=d.training, help="where DPO rounds run")
    p.add_argument(
        "--max-rounds", type=int, default=None, help="stop fine-tuning after this many DPO rounds (default: no limit)"
    )
    p.add_argument(
        "--dpo-steps", type=int, default=None, help="optimizer steps per DPO round (default: DpoSettings' own)"
    )
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(func=_run)
