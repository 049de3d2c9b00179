"""Scenario library: named disturbance trajectories estimated from historical episodes."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._durable import atomic_savez
from .errors import InvalidArgumentError, ScenarioError

__all__ = ["ScenarioLibrary", "as_trajectories", "scenario_distances"]


def as_trajectories(scenarios: Mapping[str, ArrayLike]) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """Validate a ``{name: (k, n) array}`` mapping.

    Returns:
        ``(names, trajectories)`` with ``trajectories`` of shape ``(S, k, n)``, float64, in the
        mapping's order.

    Raises:
        ScenarioError: empty mapping, non-string or empty or duplicate names, arrays that are not
            2-D, ragged shapes, or non-finite values.
    """
    if not isinstance(scenarios, Mapping):
        raise ScenarioError("scenarios", f"expected a mapping name -> (k, n) array, got {type(scenarios).__name__}")
    if len(scenarios) == 0:
        raise ScenarioError("scenarios", "at least one scenario is required")
    names: list[str] = []
    arrays: list[NDArray[np.float64]] = []
    for name, traj in scenarios.items():
        if not isinstance(name, str) or not name.strip():
            raise ScenarioError("scenarios", f"scenario names must be non-empty strings, got {name!r}")
        try:
            arr = np.array(traj, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ScenarioError("scenarios", f"scenario {name!r} is not numeric: {exc}") from exc
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ScenarioError("scenarios", f"scenario {name!r} must have shape (k, n), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ScenarioError("scenarios", f"scenario {name!r} contains non-finite values")
        names.append(name)
        arrays.append(arr)
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1:
        raise ScenarioError("scenarios", f"all scenarios must share one shape (k, n), got {sorted(shapes)}")
    if len(set(names)) != len(names):
        raise ScenarioError("scenarios", "scenario names must be unique")
    return tuple(names), np.stack(arrays)


@dataclass(frozen=True)
class ScenarioLibrary:
    """Named scenarios, each a disturbance trajectory ``w^s`` of shape ``(k, n)``.

    ``trajectories[i, j]`` is the disturbance expected ``j`` steps after the prediction time under
    scenario ``names[i]`` (same units as the plant's ``w``). ``counts[i]`` is how many historical
    windows the trajectory was averaged from (0 if given by hand). ``descriptions`` maps some or
    all names to a sentence stating the scenario in words (the channel reader's, see
    ``docs/reading.md``: ``LanguageToDistribution(lib, task, scoring="channel")`` needs one per
    scenario); they are saved and loaded with the library.
    """

    names: tuple[str, ...]
    trajectories: NDArray[np.float64]
    counts: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    descriptions: Mapping[str, str] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Checked here, before the dict below would silently merge repeated names into one.
        given = tuple(self.names)
        if len(set(given)) != len(given):
            repeated = sorted({n for n in given if given.count(n) > 1})
            raise ScenarioError("names", f"scenario names must be unique, repeated: {repeated}")
        try:
            arrays = np.asarray(self.trajectories, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ScenarioError("trajectories", f"expected a numeric (S, k, n) array: {exc}") from exc
        if arrays.ndim != 3 or arrays.shape[0] != len(given):
            raise ScenarioError(
                "trajectories", f"expected shape ({len(given)}, k, n), one trajectory per name, got {arrays.shape}"
            )
        names, traj = as_trajectories(dict(zip(given, arrays, strict=True)))
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "trajectories", traj)
        counts = np.asarray(self.counts, dtype=np.int64)
        if counts.size == 0:
            counts = np.zeros(len(names), dtype=np.int64)
        if counts.shape != (len(names),):
            raise ScenarioError("counts", f"expected shape ({len(names)},), got {counts.shape}")
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "descriptions", _check_descriptions(self.descriptions, names))
        traj.setflags(write=False)

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, scenarios: Mapping[str, ArrayLike], **kwargs: Any) -> ScenarioLibrary:
        """Build from a ``{name: (k, n)}`` mapping (order kept)."""
        names, traj = as_trajectories(scenarios)
        return cls(names=names, trajectories=traj, **kwargs)

    @classmethod
    def from_windows(
        cls,
        windows: ArrayLike,
        labels: Sequence[str],
        names: Sequence[str],
        *,
        descriptions: Mapping[str, str] | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> ScenarioLibrary:
        """Estimate each scenario's trajectory as the mean of the historical windows labelled with it.

        Args:
            windows: ``(N, k, n)`` observed disturbance windows ``w_{t..t+k-1}``.
            labels: ``(N,)`` scenario name of each window.
            names: the scenario order of the library; every name needs at least one window.
        """
        win = np.asarray(windows, dtype=np.float64)
        if win.ndim != 3:
            raise InvalidArgumentError("windows", f"expected shape (N, k, n), got {win.shape}")
        if len(labels) != win.shape[0]:
            raise InvalidArgumentError("labels", f"expected {win.shape[0]} labels, got {len(labels)}")
        lab = np.asarray(list(labels), dtype=object)
        trajs, counts = [], []
        for name in names:
            mask = lab == name
            if not mask.any():
                raise InvalidArgumentError("labels", f"no window is labelled {name!r}")
            trajs.append(win[mask].mean(axis=0))
            counts.append(int(mask.sum()))
        return cls(
            names=tuple(names),
            trajectories=np.stack(trajs),
            counts=np.asarray(counts, dtype=np.int64),
            descriptions=dict(descriptions or {}),
            metadata=dict(metadata or {}),
        )

    # -- access ---------------------------------------------------------------------------
    @property
    def k(self) -> int:
        """Trajectory length (prediction horizon)."""
        return int(self.trajectories.shape[1])

    @property
    def n(self) -> int:
        """Disturbance dimension."""
        return int(self.trajectories.shape[2])

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __getitem__(self, name: str) -> NDArray[np.float64]:
        try:
            return self.trajectories[self.names.index(name)]
        except ValueError:
            raise KeyError(name) from None

    def index(self, name: str) -> int:
        """Position of ``name`` in :attr:`names`."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InvalidArgumentError("name", f"unknown scenario {name!r}; known: {list(self.names)}") from None

    def with_descriptions(self, descriptions: Mapping[str, str]) -> ScenarioLibrary:
        """A copy of this library whose descriptions are ``descriptions`` (``{name: text}``)."""
        return replace(self, descriptions=dict(descriptions))

    def as_dict(self) -> dict[str, NDArray[np.float64]]:
        """``{name: (k, n)}`` in library order (what :class:`LanguageToDistribution` takes)."""
        return {name: self.trajectories[i].copy() for i, name in enumerate(self.names)}

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the library to ``path`` (``.npz``; the suffix is added if missing), atomically."""
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(p.suffix + ".npz")
        p.parent.mkdir(parents=True, exist_ok=True)
        header = json.dumps(
            {
                "names": list(self.names),
                "descriptions": dict(self.descriptions),
                "metadata": dict(self.metadata),
                "format": "instructmpc.ScenarioLibrary/1",
            }
        )
        return atomic_savez(p, trajectories=self.trajectories, counts=self.counts, header=np.array(header))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ScenarioLibrary:
        """Read a library written by :meth:`save`."""
        p = Path(path)
        if not p.exists():
            raise InvalidArgumentError("path", f"no scenario library at {str(p)!r}")
        with np.load(p, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            return cls(
                names=tuple(header["names"]),
                trajectories=np.array(data["trajectories"]),
                counts=np.array(data["counts"]),
                descriptions=header.get("descriptions", {}),
                metadata=header.get("metadata", {}),
            )


def _check_descriptions(descriptions: Any, names: tuple[str, ...]) -> dict[str, str]:
    """``descriptions`` as a plain dict of known names to strings.

    Raises:
        ScenarioError: not a mapping, a name that is not a scenario, or a text that is not a str.
    """
    if not isinstance(descriptions, Mapping):
        raise ScenarioError("descriptions", f"expected a mapping name -> text, got {type(descriptions).__name__}")
    unknown = sorted(str(n) for n in descriptions if n not in names)
    if unknown:
        raise ScenarioError("descriptions", f"descriptions of unknown scenarios {unknown}; known: {list(names)}")
    bad = sorted(str(n) for n, t in descriptions.items() if not isinstance(t, str))
    if bad:
        raise ScenarioError("descriptions", f"the descriptions of {bad} are not strings")
    return {n: descriptions[n] for n in names if n in descriptions}


def scenario_distances(window: ArrayLike, trajectories: ArrayLike) -> NDArray[np.float64]:
    """``dist(w, w^s)`` for every scenario.

    Args:
        window: ``(h, n)`` revealed disturbances ``w_{t..t+h-1}``, ``1 <= h <= k``.
        trajectories: ``(S, k, n)`` scenario trajectories.

    Returns:
        ``(S,)`` Frobenius distances ``||w - w^s[:h]||``.
    """
    w = np.asarray(window, dtype=np.float64)
    W = np.asarray(trajectories, dtype=np.float64)
    if W.ndim != 3:
        raise InvalidArgumentError("trajectories", f"expected shape (S, k, n), got {W.shape}")
    if w.ndim != 2 or w.shape[1] != W.shape[2] or not (1 <= w.shape[0] <= W.shape[1]):
        raise InvalidArgumentError(
            "window", f"expected shape (h, {W.shape[2]}) with 1 <= h <= {W.shape[1]}, got {w.shape}"
        )
    if not np.all(np.isfinite(w)):
        raise InvalidArgumentError("window", "contains non-finite values")
    diff = W[:, : w.shape[0]] - w[None]
    return np.sqrt(np.einsum("skn,skn->s", diff, diff))
