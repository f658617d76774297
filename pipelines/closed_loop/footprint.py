"""The ego's box: what collision and drivable-area checks, reactive agents and renders all draw."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EgoFootprint:
    """Lyft poses are the box centre; nuPlan's are the rear axle, ``centre_offset`` m behind the centre."""

    length: float
    width: float
    centre_offset: float = 0.0
