"""Point-collection rules: still-window averaging, surface spacing, pivot pose selection.

Pure functions on timestamped samples; the service feeds them from the pose stream.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from registration_service.config import CollectionSettings


class CollectionRefused(Exception):
    """A point could not be collected; the message says why."""


@dataclass(frozen=True)
class TipSample:
    """One valid stylus-tip position in the Reference frame (mm) at a monotonic arrival time (s)."""

    time: float
    position: np.ndarray


@dataclass(frozen=True)
class StillPoint:
    position: np.ndarray
    spread_mm: float
    frames: int
    duration_s: float


def _spread(positions: np.ndarray) -> tuple[np.ndarray, float]:
    mean = positions.mean(axis=0)
    rms_radius = float(np.sqrt(np.mean(np.sum((positions - mean) ** 2, axis=1))))
    return mean, rms_radius


def still_window_average(
    samples: Sequence[TipSample], now: float, settings: CollectionSettings
) -> StillPoint:
    """Average of the newest still window.

    Uses every valid sample of the last ``window_s`` seconds; if that window includes motion, retries
    with only the newest ``min_frames`` samples (the stylus may have just come to rest). The spread is
    the RMS distance of the samples from their mean; it must stay below ``max_spread_mm``.
    """
    recent = [s for s in samples if now - settings.window_s <= s.time <= now]
    if len(recent) < settings.min_frames:
        raise CollectionRefused(
            f"only {len(recent)} valid frames in the last {settings.window_s:g} s "
            f"(need {settings.min_frames}); hold the stylus still in view"
        )
    best_spread = math.inf
    for window in (recent, recent[-settings.min_frames :]):
        positions = np.array([s.position for s in window], dtype=float)
        mean, spread = _spread(positions)
        if spread < settings.max_spread_mm:
            return StillPoint(mean, spread, len(window), window[-1].time - window[0].time)
        best_spread = min(best_spread, spread)
    raise CollectionRefused(
        f"stylus moving: tip spread {best_spread:.2f} mm RMS over the last {settings.min_frames} frames "
        f"(limit {settings.max_spread_mm:g} mm)"
    )


def far_from_all(point: np.ndarray, existing: Sequence[np.ndarray], min_distance_mm: float) -> bool:
    """True if ``point`` is at least ``min_distance_mm`` from every existing point."""
    if not existing:
        return True
    distances = np.linalg.norm(np.asarray(existing, dtype=float) - point, axis=1)
    return bool(distances.min() >= min_distance_mm)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the relative rotation between the upper 3x3 blocks of two poses."""
    relative = a[:3, :3].T @ b[:3, :3]
    cosine = (np.trace(relative) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cosine))))


@dataclass
class PivotRecorder:
    """Keeps StylusToReference poses for pivot calibration, skipping near-duplicates.

    A pose is kept when it turned at least ``min_angle_deg`` or moved ``min_move_mm`` from the last kept
    pose (a static stylus adds nothing to a pivot fit; OpenIGTLink-plus §5.4).
    """

    min_angle_deg: float = 1.0
    min_move_mm: float = 1.0
    max_poses: int = 2000

    def __post_init__(self) -> None:
        self.poses: list[np.ndarray] = []
        self.frames_seen = 0

    def offer(self, pose: np.ndarray) -> bool:
        self.frames_seen += 1
        if len(self.poses) >= self.max_poses:
            return False
        if self.poses:
            last = self.poses[-1]
            moved = float(np.linalg.norm(pose[:3, 3] - last[:3, 3]))
            if rotation_angle_deg(last, pose) < self.min_angle_deg and moved < self.min_move_mm:
                return False
        self.poses.append(np.array(pose, dtype=float))
        return True
