"""Prints the requirements of the given extras (comma-separated) from pyproject.toml, one per
argument, so `make venv` installs them before the package itself is built."""

import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the package runs there, this build helper does not
    sys.exit("scripts/extra_requirements.py needs Python >= 3.11 (tomllib) to read pyproject.toml")

project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
reqs = list(project["dependencies"])
for extra in sys.argv[1].split(",") if len(sys.argv) > 1 else []:
    reqs += project["optional-dependencies"][extra]
print(" ".join(r.replace(" ", "") for r in reqs))
