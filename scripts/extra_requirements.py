"""Prints the requirements of the given extras (comma-separated) from pyproject.toml, one per
argument, so `make venv` installs them before the package itself is built."""

import sys
import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
reqs = list(project["dependencies"])
for extra in sys.argv[1].split(",") if len(sys.argv) > 1 else []:
    reqs += project["optional-dependencies"][extra]
print(" ".join(r.replace(" ", "") for r in reqs))
