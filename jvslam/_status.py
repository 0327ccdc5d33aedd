"""Status codes returned by jit-compiled steps instead of raising (see docs/conventions.md).

A step returns ``(new_state, status)`` where ``status`` is an int32 bit mask; ``describe``
turns it into words at the imperative edge.
"""

from __future__ import annotations

import enum


class Status(enum.IntFlag):
    OK = 0
    NONFINITE_INPUT = 1  # a measurement or control contained NaN/Inf and was ignored
    NONFINITE_STATE = 2  # the update would have produced NaN/Inf; the state was kept
    NOT_POSITIVE_DEFINITE = 4  # innovation covariance not SPD; update skipped
    GATED = 8  # measurement rejected by its chi-square gate
    BEHIND_CAMERA = 16  # point behind the camera / outside the image
    NOT_CONVERGED = 32  # iterative solver hit its iteration limit
    LOST = 64  # too few measurements to constrain the state
    MAP_FULL = 128  # no free landmark slot: landmarks were evicted to make room
    DIVERGED = 256  # the covariance exceeded its bounds (or the state was reset to the prior)
    IMAGE_UNUSABLE = 512  # black / flat frame: no visual update
    FROZEN_IMAGE = 1024  # the frame repeats the previous one: no visual update
    LOW_ALTITUDE = 2048  # camera too close to the ground plane: vision paused (EKF-SLAM)


def describe(status: int) -> str:
    """Human-readable names of the bits set in ``status``."""
    s = Status(int(status))
    if s == Status.OK:
        return "ok"
    return ", ".join(m.name.lower() for m in Status if m and m in s)
