"""A picture of a registration's per-point residuals (PNG), drawn from the report dict."""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from registration_service.io.atomic import atomic_write_bytes


def render_residual_png(report: Mapping[str, Any], *, tracker_noise_mm: float | None = None) -> bytes:
    """PNG bytes: landmark residuals (bars, labelled) above surface-point distances (outliers marked)."""
    lm = report.get("landmark_registration") or {}
    sr = report.get("surface_registration") or {}
    noise = tracker_noise_mm if tracker_noise_mm is not None else report.get("tracker_noise_mm")
    landmark_res = np.asarray(sr.get("landmark_residuals_mm") or lm.get("residuals_mm") or [], dtype=float)
    labels = list(lm.get("labels") or [str(i + 1) for i in range(len(landmark_res))])
    surface_res = np.asarray(sr.get("residuals_mm") or [], dtype=float)
    outliers = np.asarray(sr.get("outlier_indices") or [], dtype=int)

    fig = Figure(figsize=(9.0, 6.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax_l, ax_s = fig.subplots(2, 1, gridspec_kw={"height_ratios": [1, 1.4]})
    status = str(report.get("status", "?"))
    tre = report.get("expected_tre_mm")
    title = f"Registration residuals — status {status}"
    if tre is not None:
        title += f", expected TRE {tre:.2f} mm"
    fig.suptitle(title, color="black" if status == "ok" else "firebrick")

    if landmark_res.size:
        which = "after surface registration" if sr.get("landmark_residuals_mm") else "paired-point"
        x = np.arange(len(landmark_res))
        ax_l.bar(x, landmark_res, color="tab:blue")
        ax_l.set_xticks(x, labels[: len(landmark_res)], rotation=45 if len(x) > 8 else 0, fontsize=8)
        rms = float(np.sqrt(np.mean(landmark_res**2)))
        ax_l.axhline(rms, color="tab:blue", linestyle="--", linewidth=1, label=f"RMS {rms:.2f} mm")
        ax_l.set_title(f"Landmarks ({which})", fontsize=10)
    else:
        ax_l.text(0.5, 0.5, "no landmarks", ha="center", va="center", transform=ax_l.transAxes)
    ax_l.set_ylabel("residual (mm)")

    if surface_res.size:
        idx = np.arange(1, len(surface_res) + 1)
        inlier = np.ones(len(surface_res), dtype=bool)
        inlier[outliers[(outliers >= 0) & (outliers < len(surface_res))]] = False
        ax_s.scatter(idx[inlier], surface_res[inlier], s=10, color="tab:green", label="surface point")
        if (~inlier).any():
            ax_s.scatter(
                idx[~inlier],
                surface_res[~inlier],
                s=40,
                marker="x",
                color="firebrick",
                label=f"outlier ({int((~inlier).sum())})",
            )
        stats = sr.get("surface_distance_mm") or {}
        if "rms" in stats:
            ax_s.axhline(
                stats["rms"],
                color="tab:green",
                linestyle="--",
                linewidth=1,
                label=f"RMS (all points) {stats['rms']:.2f} mm",
            )
        ax_s.set_title(
            f"Surface points: distance to the model ({sr.get('iterations', '?')} iterations, "
            f"{'converged' if sr.get('converged') else 'not converged'})",
            fontsize=10,
        )
    else:
        ax_s.text(0.5, 0.5, "no surface points", ha="center", va="center", transform=ax_s.transAxes)
    fle = report.get("landmark_error_mm")
    if fle is not None and landmark_res.size:
        ax_l.axhline(
            float(fle),
            color="darkorange",
            linestyle=":",
            linewidth=1.2,
            label=f"landmark error {float(fle):.2f} mm",
        )
    for ax, values in ((ax_l, landmark_res), (ax_s, surface_res)):
        if noise is not None and (ax is ax_s or fle is None):
            ax.axhline(
                float(noise),
                color="gray",
                linestyle=":",
                linewidth=1.2,
                label=f"tracker noise {float(noise):.2f} mm",
            )
        top = max([float(values.max()) if values.size else 0.0, float(noise or 0.0), 0.1])
        if ax is ax_l and fle is not None:
            top = max(top, float(fle))
        ax.set_ylim(0, 1.35 * top)  # headroom for the legend
        ax.grid(axis="y", alpha=0.3)
    ax_s.set_xlabel("point number")
    ax_s.set_ylabel("distance (mm)")
    for ax in (ax_l, ax_s):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_residual_png(
    path: str | Path, report: Mapping[str, Any], *, tracker_noise_mm: float | None = None
) -> None:
    """Write the residual picture for ``report`` to ``path`` (atomically)."""
    atomic_write_bytes(path, render_residual_png(report, tracker_noise_mm=tracker_noise_mm))
