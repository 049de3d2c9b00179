"""Reading the saved configuration of a run made before a field existed.

A resumed experiment must have the configuration of the run it continues. A field added to the
configurations later is missing from the saved one; it reads as the value the old run used,
which is the field's default in the experiments (the committed runs' rule).
"""

from __future__ import annotations

from typing import Any

__all__ = ["ADDED_FIELDS", "ROBOT_ADDED_FIELDS", "with_added_fields"]

#: Fields added to the robot and energy configurations after runs were committed, with the
#: value those runs used.
#: The gated rows' trust gate (``gate_lam0``, ``gate_step``): runs without them had no gated rows,
#: so the defaults are what a resumed run adds.
ADDED_FIELDS: dict[str, Any] = {"repeats": 0, "validation": None, "gate_lam0": 1.0, "gate_step": "adaptive"}
#: Fields added to the robot configuration only: ``full`` (the runs before it ran every method).
ROBOT_ADDED_FIELDS: dict[str, Any] = {**ADDED_FIELDS, "full": True}


def with_added_fields(config: dict[str, Any], added: dict[str, Any] = ADDED_FIELDS) -> dict[str, Any]:
    """``config`` (a saved configuration dict) with the fields of ``added`` it lacks."""
    return {**added, **config}
