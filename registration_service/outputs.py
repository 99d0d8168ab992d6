"""The files a session folder holds besides its journal.

``registration-report.json`` (the report), ``registration-errors.csv`` (error table),
``ReferenceToRas.h5`` (ITK transform Slicer loads), ``CollectedLandmarks.mrk.json`` and
``SurfacePoints.mrk.json`` (collected points in the Reference frame: put them under the
ReferenceToRas transform in Slicer), and ``residuals.png`` (per-point residuals).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from registration_service.session import SessionState

logger = logging.getLogger(__name__)

REPORT_NAME = "registration-report.json"
ERROR_TABLE_NAME = "registration-errors.csv"
TRANSFORM_NAME = "ReferenceToRas.h5"
LANDMARKS_NAME = "CollectedLandmarks.mrk.json"
SURFACE_NAME = "SurfacePoints.mrk.json"
PLOT_NAME = "residuals.png"


def write_session_outputs(folder: Path, state: SessionState, report: dict[str, Any]) -> list[Path]:
    """Write every output that the current state supports; returns the paths written."""
    from registration_service.io.points import write_markups_json
    from registration_service.io.transforms import write_itk_transform
    from registration_service.report import write_error_table_csv, write_report

    written: list[Path] = []
    write_report(folder / REPORT_NAME, report)
    written.append(folder / REPORT_NAME)
    write_error_table_csv(folder / ERROR_TABLE_NAME, report)
    written.append(folder / ERROR_TABLE_NAME)
    matrix = state.reference_to_ras
    if matrix is not None:
        write_itk_transform(folder / TRANSFORM_NAME, matrix)
        written.append(folder / TRANSFORM_NAME)
    # A file the current state no longer supports (withdrawn registration, cleared points) must not linger.
    stale = [] if matrix is not None else [TRANSFORM_NAME]
    stale += [] if state.landmarks else [LANDMARKS_NAME]
    stale += [] if state.surface else [SURFACE_NAME]
    stale += [] if report.get("landmark_registration") or report.get("surface_registration") else [PLOT_NAME]
    for name in stale:
        (folder / name).unlink(missing_ok=True)
    planned = state.planned
    if state.landmarks:
        indices = sorted(state.landmarks)
        labels = [
            planned.labels[i - 1] if planned is not None and i <= len(planned.labels) else f"L{i}"
            for i in indices
        ]
        positions = np.array([state.landmarks[i].position for i in indices])
        write_markups_json(folder / LANDMARKS_NAME, labels, positions, name="CollectedLandmarks")
        written.append(folder / LANDMARKS_NAME)
    if state.surface:
        positions = np.array([p.position for p in state.surface])
        labels = [f"S-{i + 1}" for i in range(len(state.surface))]
        write_markups_json(folder / SURFACE_NAME, labels, positions, name="SurfacePoints")
        written.append(folder / SURFACE_NAME)
    if report.get("landmark_registration") or report.get("surface_registration"):
        try:
            from registration_service.residual_plot import write_residual_png
        except ImportError:
            logger.debug("residual plot module not available")
        else:
            noise = report.get("tracker_noise_mm")
            write_residual_png(
                folder / PLOT_NAME,
                report,
                tracker_noise_mm=float(noise) if isinstance(noise, (int, float)) else None,
            )
            written.append(folder / PLOT_NAME)
    return written


class SessionOutputWriter:
    """Writes session files on one worker thread, so the event loop never waits for them.

    Drawing the residual plot and writing the transform take a few hundred milliseconds on a loaded cart;
    on the loop that delayed every status reply and the pose book behind them. A folder that already has a
    write queued gets only the newest state written (each call passes a snapshot: ``SessionState.copy()``).
    """

    def __init__(self) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="session-outputs")
        self._lock = threading.Lock()
        self._pending: dict[Path, tuple[SessionState, dict[str, Any]]] = {}
        self._last: Future[None] | None = None

    def submit(self, folder: Path, state: SessionState, report: dict[str, Any]) -> None:
        with self._lock:
            queued = folder in self._pending
            self._pending[folder] = (state, report)
            if not queued:
                self._last = self._executor.submit(self._write, folder)

    def flush(self, timeout_s: float | None = None) -> None:
        """Wait until every submitted state is on disk (one worker: the last job ends after all others)."""
        with self._lock:
            last = self._last
        if last is not None:
            last.result(timeout_s)

    def _write(self, folder: Path) -> None:
        with self._lock:
            state, report = self._pending.pop(folder)
        try:
            write_session_outputs(folder, state, report)
        except Exception:
            logger.exception("writing session outputs to %s failed", folder)
