"""Which arm points: per person and hand, a small state machine over arm features.

A pointing arm, as people point at something across a room (Mayer et al., CHI 2015 and 2018;
the eye-fingertip ray of the literature), is
- extended: the fingertip is nearly as far from the shoulder as the arm is long (the chain
  shoulder-elbow-wrist-hand-tip measured in the same frame, so body size does not matter).
  Hands on the hips, a hand scratching the head or holding the chin, a bent waving arm, all
  fold the elbow: the tip comes within ~0.75 of the arm's length of the shoulder;
- raised: the arm is lifted well away from hanging (angle of shoulder -> tip from the body's
  down, taken along the spine, not a world axis). An arm swinging while walking swings the
  upper arm ~20 degrees and flexes the elbow up to ~40: the tip stays within ~45 degrees of
  hanging; a display's lower edge (0.5-1 m high) pointed at from 1.5-4 m away puts the arm
  65 degrees or more from hanging;
- held still: people hold a pointing arm for a moment (the pointer "dwells"); a wave moves
  the hand back and forth at 1.5-3 Hz over tens of centimetres, a swing at the walking cadence.
  Stillness is the RMS spread of the tip over the last WINDOW frames;
- not on a surface: a hand touching a surface touches, it does not point.
Every rule has a start and a looser keep threshold (hysteresis), and a start needs START_FRAMES
frames in a row: a wave's turning point is still for an instant, a pointing hold for hundreds
of ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WINDOW = 5  # frames (167 ms at 30 Hz) of tip positions for stillness
START_FRAMES = 2  # consecutive qualifying frames to start
END_FRAMES = 4  # consecutive failing frames to end (a hold survives a noisy frame or three)


@dataclass(frozen=True)
class PointingRules:
    extension_start: float = 0.88
    extension_keep: float = 0.80
    raise_start_deg: float = 55.0
    raise_keep_deg: float = 45.0
    still_start_mm: float = 45.0  # RMS spread of the tip over WINDOW frames
    still_keep_mm: float = 90.0


@dataclass
class ArmFeatures:
    """One arm in one frame."""

    extension: float  # |tip - shoulder| / arm chain length
    raised_deg: float  # angle of shoulder->tip from the body's down
    spread_mm: float  # RMS spread of the tip over the window (inf until it is full)


class HandState:
    """Pointing or not, for one hand of one person, with hysteresis and minimum holds."""

    def __init__(self, rules: PointingRules):
        self.rules = rules
        self.active = False
        self.run = 0  # consecutive frames for the opposite state

    def qualifies(self, f: ArmFeatures, touching: bool) -> bool:
        r = self.rules
        if touching or not np.isfinite(f.spread_mm):
            return False
        if self.active:
            return (f.extension >= r.extension_keep and f.raised_deg >= r.raise_keep_deg
                    and f.spread_mm <= r.still_keep_mm)
        return (f.extension >= r.extension_start and f.raised_deg >= r.raise_start_deg
                and f.spread_mm <= r.still_start_mm)

    def step(self, f: ArmFeatures | None, touching: bool = False) -> bool:
        """Advance one frame (f None: the arm is not tracked); returns whether it points."""
        ok = f is not None and self.qualifies(f, touching)
        if ok != self.active:
            self.run += 1
            if self.run >= (START_FRAMES if ok else END_FRAMES) or (touching and not ok):
                self.active, self.run = ok, 0
        else:
            self.run = 0
        return self.active

    def reset(self) -> None:
        self.active, self.run = False, 0
