"""Traffic-signal controller of the intersection: protected phases plus an exclusive pedestrian phase.

Phases: north-south through (straight and right from both approaches), north-south protected lefts, the
same east-west, then WALK. No two movements that are green together cross inside the intersection; the
all-red that follows each green lasts until the intersection is empty, and pedestrians walk only while every
vehicle signal is red. This is what makes "no two boxes ever overlap" true by construction, not by luck.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipelines.sample.city import Signal

PHASES = (("TL_N", "TL_S"), ("TL_NL", "TL_SL"), ("TL_E", "TL_W"), ("TL_EL", "TL_WL"))
SIGNAL_IDS = tuple(sorted(s for phase in PHASES for s in phase))


@dataclass
class SignalTiming:
    green_s: float = 9.0
    yellow_s: float = 3.5
    min_all_red_s: float = 1.5
    walk_s: float = 15.0
    min_ped_clear_s: float = 1.5


class SignalController:
    """Steps the phase machine; ``states()`` gives the colour of every approach's signal."""

    def __init__(self, timing: SignalTiming, start_phase: int = 0):
        self.timing = timing
        self.index = start_phase % len(PHASES)
        self.stage = "green"  # green -> yellow -> all_red -> (next approach | walk -> ped_clear)
        self.elapsed = 0.0

    @property
    def walk_on(self) -> bool:
        return self.stage == "walk"

    def walk_time_left(self) -> float:
        return self.timing.walk_s - self.elapsed if self.walk_on else 0.0

    def states(self) -> dict[str, Signal]:
        out = {sid: Signal.RED for sid in SIGNAL_IDS}
        if self.stage in ("green", "yellow"):
            for sid in PHASES[self.index]:
                out[sid] = Signal.GREEN if self.stage == "green" else Signal.YELLOW
        return out

    def step(self, dt: float, intersection_clear: bool, crosswalks_clear: bool) -> None:
        self.elapsed += dt
        t = self.timing
        if self.stage == "green" and self.elapsed >= t.green_s:
            self._enter("yellow")
        elif self.stage == "yellow" and self.elapsed >= t.yellow_s:
            self._enter("all_red")
        elif self.stage == "all_red" and self.elapsed >= t.min_all_red_s and intersection_clear:
            if self.index == len(PHASES) - 1:
                self._enter("walk")
            else:
                self.index += 1
                self._enter("green")
        elif self.stage == "walk" and self.elapsed >= t.walk_s:
            self._enter("ped_clear")
        elif self.stage == "ped_clear" and self.elapsed >= t.min_ped_clear_s and crosswalks_clear:
            self.index = 0
            self._enter("green")

    def _enter(self, stage: str) -> None:
        self.stage = stage
        self.elapsed = 0.0
