""":class:`JointL2D` lives in :mod:`instructmpc.l2d.joint` (it is an L2D); re-exported here so old
imports keep working."""

from __future__ import annotations

from ..l2d.joint import JointL2D

__all__ = ["JointL2D"]
