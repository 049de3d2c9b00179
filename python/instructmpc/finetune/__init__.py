"""Closed-loop fine-tuning of the L2D module: preference pairs, a durable store, DPO rounds.

torch / trl / peft are imported only inside :func:`dpo_round`, :func:`save_adapter` and
:func:`load_adapter`.
"""

from .dpo import DpoMetrics, DpoSettings, attach_lora, dpo_round, latest_adapter, load_adapter, save_adapter
from .pairs import PreferencePair, preference_pairs, scenario_distances
from .store import PreferenceStore

__all__ = [
    "DpoMetrics",
    "DpoSettings",
    "PreferencePair",
    "PreferenceStore",
    "attach_lora",
    "dpo_round",
    "latest_adapter",
    "load_adapter",
    "preference_pairs",
    "save_adapter",
    "scenario_distances",
]
