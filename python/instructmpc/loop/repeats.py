"""Pairs from texts that repeat: which revealed windows form pairs, and what ``threshold`` counts.

A feed with a small vocabulary (a radar's templates, a building's calendar, a held "all quiet"
report) shows the same text at many steps. Every revealed window is evidence about its text (the
paper's rule), but counting all of it would let one frequent text drown the rest and would run a
round every few hours on the energy plant (24 windows a day on one text). The rule, with
``repeats = N`` (:class:`~instructmpc.InstructMPC`'s argument):

- **pairs**: a revealed window forms pairs (the pair rule, ``pairs_per_step``) if its text has
  formed pairs at fewer than ``N`` windows of the current episode; so a text gives at most ``N``
  windows' pairs per episode, however often it repeats;
- **threshold**: counts the *first-window* pairs, those of the first window of each
  (text, episode) that formed pairs. Where no text repeats within an episode this is every pair
  (the count of runs made with the first-seen rule); a text seen again in a later episode counts
  again there (it is new evidence under a possibly changed model), so a plant with a dozen
  distinct texts keeps reaching its threshold;
- **rounds**: a round trains, per distinct text, on the pairs of its ``N`` most recent windows
  (:func:`~instructmpc.loop.training.select_pairs`), so a text seen in every episode weighs at most
  ``N`` windows, as much as a text that repeats within one episode.

``repeats = 0`` is the first-seen rule of earlier versions: a text forms pairs only at the first
window it is ever revealed in (``seen.jsonl`` records the texts), and a round uses every pair.

The index is rebuilt from the stores on resume (a pair records its text, episode and step), so it
needs no file of its own and a replayed episode forms exactly the pairs it formed before.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

from ..finetune.pairs import PreferencePair

__all__ = ["RepeatIndex"]


class RepeatIndex:
    """The windows at which each (text, episode) formed pairs, and the first-window pair count.

    Args:
        repeats: windows per text per episode that form pairs (>= 1; checked by the settings).
    """

    def __init__(self, repeats: int) -> None:
        self.repeats = repeats
        self._windows: dict[tuple[str, int], set[int]] = {}  # (text, episode) -> steps, all modules
        self._first: dict[tuple[str, str, int], int] = {}  # (module, text, episode) -> first step
        self._keys: set[tuple[str, str]] = set()  # (module, pair key): a replayed window adds nothing
        self.first_window_pairs = 0

    def rebuild(self, stores: Mapping[str, Iterable[PreferencePair]]) -> None:
        """Index the pairs already stored (``{module: pairs}``, oldest first)."""
        self._windows.clear()
        self._first.clear()
        self._keys.clear()
        self.first_window_pairs = 0
        for module, pairs in stores.items():
            self.record(module, list(pairs))

    def admits(self, context: str, episode: int, t: int) -> bool:
        """Whether the window of step ``t`` of ``episode`` with ``context`` forms pairs."""
        seen = self._windows.get((context, episode))
        return seen is None or t in seen or len(seen) < self.repeats

    def record(self, module: str, pairs: Sequence[PreferencePair]) -> list[PreferencePair]:
        """Index ``module``'s pairs; returns those not indexed before (the ones to store)."""
        new = []
        for p in pairs:
            key = (module, p.key)
            if key in self._keys:
                continue
            self._keys.add(key)
            new.append(p)
            self._windows.setdefault((p.context, p.episode), set()).add(p.t)
            if self._first.setdefault((module, p.context, p.episode), p.t) == p.t:
                self.first_window_pairs += 1
        return new
