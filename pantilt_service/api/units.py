"""Degrees at the edge: the core's :class:`~pantilt_service.core.angles.Angles`, as the API has imported it."""

from __future__ import annotations

from ..core.angles import JOG_MAX_DEG_S, Angles

__all__ = ["JOG_MAX_DEG_S", "Angles"]
