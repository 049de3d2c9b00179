"""Print the header of a benchmark run (``make bench``): when, which commit, how loaded the machine
was. The benchmark files in ``results/bench/`` are read with it: this machine is shared, so the
ratios (both sides measured in the same run) matter more than the absolute times."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess


def main() -> None:
    """Writes ``key: value`` lines to stdout."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False)
    status = ["git", "status", "--porcelain", "--untracked-files=no"]
    dirty = subprocess.run(status, capture_output=True, text=True, check=False).stdout.strip()
    print(f"date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}")
    print(f"commit: {commit.stdout.strip() or 'unknown'}{' (with uncommitted changes)' if dirty else ''}")
    print(f"cpus: {os.cpu_count()}  machine: {platform.machine()}  python: {platform.python_version()}")
    print("load average (1, 5, 15 min): " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))


if __name__ == "__main__":
    main()
