"""Reading the saved configuration of a run made before a field existed.

A resumed experiment must have the configuration of the run it continues. A field added to the
configurations later is missing from the saved one; it reads as the value the old run used,
which is the field's default in the experiments (the committed runs' rule).
"""

from __future__ import annotations

from typing import Any

__all__ = ["ADDED_FIELDS", "with_added_fields"]

#: Fields added to the robot and energy configurations after runs were committed, with the
#: value those runs used.
ADDED_FIELDS: dict[str, Any] = {"repeats": 0, "validation": None}


def with_added_fields(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` (a saved configuration dict) with the :data:`ADDED_FIELDS` it lacks."""
    return {**ADDED_FIELDS, **config}
