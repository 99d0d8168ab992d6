"""Marker-based pose measurement of the simulated sensor (ndi-capi.md §10, "realistic poses").

True tool pose → marker positions → visibility and volume checks → Gaussian noise → Kabsch fit of the
tool definition → reported pose and RMS fit error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocols.ndi import PORT_OUT_OF_VOLUME, PORT_PARTIALLY_OUT_OF_VOLUME, ToolDefinition

from .geometry import apply, kabsch


@dataclass(frozen=True)
class MeasurementVolume:
    """The characterised pyramid in front of the sensor (tracker z negative), plus a wider field of
    view in which markers are still seen but flagged out of volume. Half-widths grow with distance."""

    near_mm: float = 557.0
    far_mm: float = 1336.0
    half_width_x_per_mm: float = 0.36
    half_width_y_per_mm: float = 0.30
    view_near_mm: float = 300.0
    view_far_mm: float = 2400.0
    view_half_width_per_mm: float = 0.75

    def inside(self, points: np.ndarray) -> np.ndarray:
        d = -points[:, 2]
        return (
            (d >= self.near_mm)
            & (d <= self.far_mm)
            & (np.abs(points[:, 0]) <= self.half_width_x_per_mm * d)
            & (np.abs(points[:, 1]) <= self.half_width_y_per_mm * d)
        )

    def in_view(self, points: np.ndarray) -> np.ndarray:
        d = -points[:, 2]
        w = self.view_half_width_per_mm * d
        return (
            (d >= self.view_near_mm)
            & (d <= self.view_far_mm)
            & (np.abs(points[:, 0]) <= w)
            & (np.abs(points[:, 1]) <= w)
        )


@dataclass(frozen=True)
class Measurement:
    """One tool in one frame. ``pose`` (ToolToTracker) and ``error`` are None when it is not tracked;
    ``volume_bits`` holds PORT_OUT_OF_VOLUME / PORT_PARTIALLY_OUT_OF_VOLUME."""

    pose: np.ndarray | None
    error: float | None
    volume_bits: int
    markers_used: int


def measure(
    definition: ToolDefinition,
    tool_to_tracker: np.ndarray,
    rng: np.random.Generator,
    sigma_mm: float,
    volume: MeasurementVolume,
    visible: bool = True,
) -> Measurement:
    local = definition.markers
    world = apply(tool_to_tracker, local)
    if not visible:
        return Measurement(None, None, 0, 0)
    seen = volume.in_view(world)
    normals = definition.marker_normals
    if normals.shape == local.shape and np.linalg.norm(normals, axis=1).min() > 0:
        n_world = normals @ tool_to_tracker[:3, :3].T
        n_world /= np.linalg.norm(n_world, axis=1)[:, None]
        to_sensor = -world / np.linalg.norm(world, axis=1)[:, None]
        cos_angle = np.einsum("ij,ij->i", n_world, to_sensor)
        seen &= cos_angle >= math.cos(math.radians(definition.max_marker_angle_deg)) - 1e-12
    inside = volume.inside(world)
    volume_bits = 0
    if seen.any():
        if not inside[seen].any():
            volume_bits = PORT_OUT_OF_VOLUME
        elif not inside[seen].all():
            volume_bits = PORT_PARTIALLY_OUT_OF_VOLUME
    count = int(seen.sum())
    if count < max(3, definition.min_markers):
        return Measurement(None, None, volume_bits, count)
    measured = world[seen] + rng.normal(0.0, sigma_mm, size=(count, 3))
    fit = kabsch(local[seen], measured)
    residual = apply(fit, local[seen]) - measured
    error = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return Measurement(fit, error, volume_bits, count)


def marker_sigma_for_tip_rms(
    definition: ToolDefinition, tip_in_tool: np.ndarray, tip_rms_mm: float, trials: int = 1000, seed: int = 7
) -> float:
    """Per-axis marker noise σ that gives ``tip_rms_mm`` RMS 3D error at ``tip_in_tool`` after the fit.

    Small-noise fits are linear in σ, so one Monte-Carlo run at σ = 1 mm scales exactly.
    """
    if tip_rms_mm <= 0:
        return 0.0
    rng = np.random.default_rng(seed)
    local = definition.markers
    tip = np.asarray(tip_in_tool, dtype=float)
    sq = 0.0
    unit = 1e-3  # stay in the linear regime
    for _ in range(trials):
        fit = kabsch(local, local + rng.normal(0.0, unit, size=local.shape))
        sq += float(np.sum((apply(fit, tip) - tip) ** 2))
    rms_at_unit = math.sqrt(sq / trials) / unit
    return tip_rms_mm / rms_at_unit
