"""The registration workflow: what each command does to the session.

Every operation validates first, computes second, and commits last (journal, fsync, then the
in-memory state), so a refused or failed operation leaves the session exactly as it was. Transport
(OpenIGTLink) lives in :mod:`registration_service.service`; the command table in
:mod:`registration_service.commands`.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from registration_service.collection import (
    CollectionRefused,
    PivotRecorder,
    StillPoint,
    TipSample,
    far_from_all,
    still_window_average,
)
from registration_service.config import ServiceConfig
from registration_service.poses import Pose, PoseBook, ToolState
from registration_service.session import (
    GROUPS,
    LANDMARKS,
    CollectedPoint,
    Session,
    SessionState,
    SessionStore,
)

logger = logging.getLogger(__name__)

MAX_MODEL_VERTICES = 2_000_000
PREPARED_CACHE_SIZE = 3
_PREPARED_MODELS: dict[str, Any] = {}
MAX_PLANNED_LANDMARKS = 200


class CommandFailed(Exception):
    """The operation was refused or failed; nothing changed. ``metadata`` travels with the reply."""

    def __init__(self, message: str, metadata: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.metadata = metadata or {}


@dataclass(frozen=True)
class Outcome:
    message: str
    metadata: dict[str, str] = field(default_factory=dict)


def _fmt(value: float) -> str:
    return f"{value:.4f}"


def _matrix_list(matrix: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(matrix, dtype=float)]


def validate_mesh(vertices: np.ndarray, triangles: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Shape, finiteness and index checks for a model; raises CommandFailed naming the problem."""
    v = np.asarray(vertices, dtype=float)
    t = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise CommandFailed(f"{what}: needs at least 3 vertices as (N, 3), got shape {v.shape}")
    if len(v) > MAX_MODEL_VERTICES:
        raise CommandFailed(f"{what}: {len(v)} vertices exceeds the limit of {MAX_MODEL_VERTICES}")
    if not np.all(np.isfinite(v)):
        raise CommandFailed(f"{what}: vertex coordinates contain NaN or infinity")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) < 1:
        raise CommandFailed(f"{what}: needs at least one triangle as (M, 3), got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise CommandFailed(f"{what}: triangle indices must be integers")
    if t.min() < 0 or t.max() >= len(v):
        raise CommandFailed(f"{what}: triangle index out of range 0..{len(v) - 1}")
    return v, t.astype(np.int64)


def validate_planned(labels: list[str], positions: np.ndarray, what: str) -> tuple[list[str], np.ndarray]:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise CommandFailed(f"{what}: needs at least 3 points as (N, 3), got shape {p.shape}")
    if len(p) > MAX_PLANNED_LANDMARKS:
        raise CommandFailed(f"{what}: {len(p)} points exceeds the limit of {MAX_PLANNED_LANDMARKS}")
    if not np.all(np.isfinite(p)):
        raise CommandFailed(f"{what}: coordinates contain NaN or infinity")
    if len(labels) != len(p):
        raise CommandFailed(f"{what}: {len(labels)} labels for {len(p)} points")
    names = [label or f"L{i + 1}" for i, label in enumerate(labels)]
    return names, p


OutputsListener = Callable[[], None]


class Workflow:
    """The session and everything a command can do to it."""

    def __init__(
        self, config: ServiceConfig, poses: PoseBook, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config
        self.poses = poses
        self.clock = clock
        self.store = SessionStore(config.session_dir)
        self.session: Session | None = None
        self.resumed = False
        self._listeners: list[OutputsListener] = []
        self._prepared: tuple[int, Any] | None = None
        self._sampling_min_distance: float | None = None
        self._pivot: PivotRecorder | None = None
        self._lock = asyncio.Lock()
        self.tracker_connected: Callable[[], bool] = lambda: False
        poses.add_listener(self._on_pose)

    # -- life cycle --------------------------------------------------------------------------
    def _defaults(self) -> dict[str, Any]:
        tip = self.config.tip_calibration
        return {
            "pointer": self.config.tools.pointer,
            "reference": self.config.tools.reference,
            "tip_calibration": None if tip is None else _matrix_list(tip),
        }

    def open(self) -> None:
        """Resume the newest unfinished session or start one, loading the configured inputs."""
        self.session, self.resumed = self.store.open_or_create(self._defaults())
        if not self.resumed:
            self._load_configured_inputs()

    def _load_configured_inputs(self) -> None:
        if self.config.model_file is not None:
            try:
                self.set_model_file(str(self.config.model_file))
            except CommandFailed as exc:
                logger.error("configured model not loaded: %s", exc)
        if self.config.planned_landmarks_file is not None:
            try:
                self.set_planned_file(str(self.config.planned_landmarks_file))
            except CommandFailed as exc:
                logger.error("configured planned landmarks not loaded: %s", exc)

    def close(self) -> None:
        """Stop without finishing the session (it resumes on the next start); outputs are brought up to date."""
        if self.session is not None:
            self._write_outputs()
            self.session.close(finished=False)
            self.session = None

    @property
    def lock(self) -> asyncio.Lock:
        return self._lock

    @property
    def state(self) -> SessionState:
        assert self.session is not None, "workflow not opened"
        return self.session.state

    def add_outputs_listener(self, listener: OutputsListener) -> None:
        self._listeners.append(listener)

    def _outputs_changed(self) -> None:
        for listener in list(self._listeners):
            try:
                listener()
            except Exception:
                logger.exception("outputs listener failed")

    def _commit(self, record: dict[str, Any]) -> None:
        assert self.session is not None
        try:
            self.session.commit(record)
        except (OSError, RuntimeError) as exc:
            raise CommandFailed(f"could not journal the change, nothing was changed: {exc}") from exc

    # -- tools -------------------------------------------------------------------------------
    def tool_states(self) -> tuple[ToolState, ToolState]:
        now = self.clock()
        return self.poses.state(self.state.pointer, now), self.poses.state(self.state.reference, now)

    def select_tools(self, pointer: str | None, reference: str | None) -> Outcome:
        new_pointer = pointer or self.state.pointer
        new_reference = reference or self.state.reference
        for key, name in (("Pointer", new_pointer), ("Reference", new_reference)):
            if len(name.encode()) > 20 or not name.isprintable() or not name:
                raise CommandFailed(
                    f"{key} '{name}' is not a valid transform name (1-20 printable characters)"
                )
        seen = self.poses.names()
        unseen = [n for n in (new_pointer, new_reference) if n not in seen]
        if seen and unseen:
            raise CommandFailed(
                f"{', '.join(unseen)} not among the transforms the tracker publishes ({', '.join(seen)})"
            )
        if self._sampling_min_distance is not None or self._pivot is not None:
            raise CommandFailed("stop surface sampling / pivot calibration before changing tools")
        self._commit({"type": "tools_selected", "pointer": new_pointer, "reference": new_reference})
        note = "" if seen else " (the tracker has not sent any transform yet)"
        return Outcome(
            f"Pointer {new_pointer}, Reference {new_reference}{note}",
            {"Pointer": new_pointer, "Reference": new_reference},
        )

    # -- inputs ------------------------------------------------------------------------------
    def set_model_file(self, path: str) -> Outcome:
        from registration_service.io.mesh import load_mesh

        file = Path(path).expanduser().resolve()
        if not file.is_file():
            raise CommandFailed(f"model file not found: {file}")
        try:
            mesh = load_mesh(file)
        except (ValueError, OSError) as exc:
            raise CommandFailed(f"model file {file} cannot be used: {exc}") from exc
        warning = (
            ""
            if mesh.space_declared
            else f"; {file.name} declares no coordinate system, read as {mesh.source_space}"
        )
        return self.set_model(np.asarray(mesh.vertices), np.asarray(mesh.triangles), str(file), warning)

    def set_model(self, vertices: np.ndarray, triangles: np.ndarray, source: str, note: str = "") -> Outcome:
        v, t = validate_mesh(vertices, triangles, f"model from {source}")
        current = self.state.model
        if (
            current is not None
            and current.vertices.shape == v.shape
            and current.triangles.shape == t.shape
            and np.array_equal(current.vertices, v)
            and np.array_equal(current.triangles, t)
        ):
            # Slicer re-pushes a node on every modification: the same model again changes nothing.
            return Outcome(
                f"model from {source} unchanged ({len(v)} vertices, {len(t)} triangles)",
                {"ModelVertices": str(len(v)), "ModelTriangles": str(len(t)), "Unchanged": "1"},
            )
        started = time.perf_counter()
        prepared = self._prepare(v, t, source)
        prepare_ms = (time.perf_counter() - started) * 1000.0
        assert self.session is not None
        if self._sampling_min_distance is not None or self._pivot is not None:
            raise CommandFailed("stop surface sampling / pivot calibration before changing the model")
        name = self.session.write_side_file("model", vertices=v, triangles=t)
        self._commit(
            {
                "type": "model_set",
                "source": source,
                "file": name,
                "vertices": len(v),
                "triangles": len(t),
                "prepare_ms": prepare_ms,
            }
        )
        self._prepared = (id(self.state.model), prepared)
        self._write_outputs()
        self._outputs_changed()
        return Outcome(
            f"model {source}: {len(v)} vertices, {len(t)} triangles{note}",
            {"ModelVertices": str(len(v)), "ModelTriangles": str(len(t))},
        )

    def _prepare(self, vertices: np.ndarray, triangles: np.ndarray, source: str) -> Any:
        from registration_service.algorithms import RegistrationInputError, prepare_model

        key = hashlib.sha256(
            np.ascontiguousarray(vertices, dtype=float).tobytes()
            + np.ascontiguousarray(triangles, dtype=np.int64).tobytes()
        ).hexdigest()
        cached = _PREPARED_MODELS.get(key)
        if cached is not None:
            return cached
        try:
            prepared = prepare_model(vertices, triangles)
        except RegistrationInputError as exc:
            raise CommandFailed(f"model from {source} cannot be used: {exc}") from exc
        # The same model comes back on Reset and on every re-push from Slicer: keep the last few.
        while len(_PREPARED_MODELS) >= PREPARED_CACHE_SIZE:
            _PREPARED_MODELS.pop(next(iter(_PREPARED_MODELS)))
        _PREPARED_MODELS[key] = prepared
        return prepared

    def prepared_model(self) -> Any:
        model = self.state.model
        if model is None:
            raise CommandFailed("no model loaded: send POLYDATA 'Model' or SetModel File=...")
        if self._prepared is None or self._prepared[0] != id(model):
            self._prepared = (id(model), self._prepare(model.vertices, model.triangles, model.source))
        return self._prepared[1]

    def set_planned_file(self, path: str) -> Outcome:
        from registration_service.io.points import load_points

        file = Path(path).expanduser().resolve()
        if not file.is_file():
            raise CommandFailed(f"planned landmarks file not found: {file}")
        try:
            points = load_points(file)
        except (ValueError, OSError) as exc:
            raise CommandFailed(f"planned landmarks file {file} cannot be used: {exc}") from exc
        return self.set_planned(list(points.labels), np.asarray(points.positions), str(file))

    def set_planned(self, labels: list[str], positions: np.ndarray, source: str) -> Outcome:
        names, p = validate_planned(labels, positions, f"planned landmarks from {source}")
        current = self.state.planned
        if (
            current is not None
            and list(current.labels) == names
            and current.positions.shape == p.shape
            and np.array_equal(current.positions, p)
        ):
            return Outcome(
                f"{len(p)} planned landmarks from {source} unchanged",
                {"PlannedLandmarks": str(len(p)), "Unchanged": "1"},
            )
        before = set(self.state.landmarks)
        self._commit({"type": "planned_set", "source": source, "labels": names, "positions": _matrix_list(p)})
        self._write_outputs()
        self._outputs_changed()
        dropped = sorted(before - set(self.state.landmarks))
        note = f"; collected landmarks {dropped} dropped (their planned point changed)" if dropped else ""
        return Outcome(
            f"{len(p)} planned landmarks from {source}: {', '.join(names)}{note}",
            {"PlannedLandmarks": str(len(p))},
        )

    def record_input_warning(self, message: str) -> None:
        logger.warning("%s", message)
        self._commit({"type": "input_warning", "message": message})
        self._outputs_changed()

    # -- collection --------------------------------------------------------------------------
    @property
    def _has_tip(self) -> bool:
        return pointer_is_tip(self.state.pointer) or self.state.tip_calibration is not None

    def _tip(self, pointer_pose: np.ndarray) -> np.ndarray:
        if pointer_is_tip(self.state.pointer):
            return pointer_pose[
                :3, 3
            ].copy()  # e.g. StylusTipToReference: the tracker applied the tip already
        tip = self.state.tip_calibration
        assert tip is not None
        return (pointer_pose @ tip)[:3, 3]

    def _require_collectable(self) -> None:
        if not self._has_tip:
            raise CommandFailed(
                "no stylus tip calibration: run StartPivotCalibration/StopPivotCalibration "
                "or set tip_calibration in the config"
            )
        if self._pivot is not None:
            raise CommandFailed("pivot calibration in progress: StopPivotCalibration first")
        pointer, reference = self.tool_states()
        for state in (pointer, reference):
            if not state.valid:
                raise CommandFailed(f"cannot collect: {state.reason}")

    async def _still_point(self) -> StillPoint:
        """Wait (up to the collection timeout) for a still window of the stylus tip."""
        settings = self.config.collection
        started = self.clock()
        deadline = started + settings.timeout_s
        while True:
            self._require_collectable()
            # Only frames that arrived after the request: the stylus may just have been moved onto the point.
            samples = [
                TipSample(p.arrival, self._tip(p.matrix))
                for p in self.poses.valid_history(self.state.pointer)
                if p.arrival >= started
            ]
            try:
                return still_window_average(samples, self.clock(), settings)
            except CollectionRefused as exc:
                if self.clock() >= deadline:
                    raise CommandFailed(f"point not collected: {exc}") from None
            await asyncio.sleep(0.02)

    def _point_record(self, kind: str, point: StillPoint, **extra: Any) -> dict[str, Any]:
        return {
            "type": kind,
            "position": [float(v) for v in point.position],
            "spread_mm": round(point.spread_mm, 4),
            "frames": point.frames,
            **extra,
        }

    async def collect_landmark(self, index: int) -> Outcome:
        planned = self.state.planned
        if planned is None:
            raise CommandFailed(
                "no planned landmarks: send POINT 'PlannedLandmarks' or SetPlannedLandmarks File=..."
            )
        if not 1 <= index <= len(planned.labels):
            raise CommandFailed(f"Index {index} out of range 1..{len(planned.labels)}")
        point = await self._still_point()
        replaced = index in self.state.landmarks
        self._commit(self._point_record("landmark_collected", point, index=index))
        self._outputs_changed()
        label = planned.labels[index - 1]
        x, y, z = point.position
        done = len(self.state.landmarks)
        return Outcome(
            f"landmark {index} ({label}) {'replaced' if replaced else 'collected'} at "
            f"({x:.2f}, {y:.2f}, {z:.2f}) mm, spread {point.spread_mm:.2f} mm over {point.frames} frames; "
            f"{done}/{len(planned.labels)} landmarks",
            {
                "Index": str(index),
                "Label": label,
                "Position": f"{x:.4f} {y:.4f} {z:.4f}",
                "SpreadMm": _fmt(point.spread_mm),
                "Frames": str(point.frames),
                "LandmarksCollected": str(done),
            },
        )

    async def collect_surface_point(self) -> Outcome:
        if self.state.model is None:
            raise CommandFailed("no model loaded: send POLYDATA 'Model' or SetModel File=...")
        point = await self._still_point()
        self._commit(self._point_record("surface_point_collected", point))
        self._outputs_changed()
        count = len(self.state.surface)
        x, y, z = point.position
        return Outcome(
            f"surface point {count} at ({x:.2f}, {y:.2f}, {z:.2f}) mm, spread {point.spread_mm:.2f} mm",
            {"Index": str(count), "Position": f"{x:.4f} {y:.4f} {z:.4f}", "SurfacePoints": str(count)},
        )

    def start_surface_sampling(self, min_distance_mm: float | None) -> Outcome:
        distance = (
            self.config.collection.surface_min_distance_mm if min_distance_mm is None else min_distance_mm
        )
        if not np.isfinite(distance) or distance <= 0 or distance > 1000:
            raise CommandFailed(f"MinDistanceMm must be in (0, 1000], got {distance}")
        if self.state.model is None:
            raise CommandFailed("no model loaded: send POLYDATA 'Model' or SetModel File=...")
        if not self._has_tip:
            raise CommandFailed("no stylus tip calibration: run a pivot calibration first")
        if self._pivot is not None:
            raise CommandFailed("pivot calibration in progress: StopPivotCalibration first")
        self._sampling_min_distance = float(distance)
        return Outcome(
            f"surface sampling started: a point every {distance:g} mm",
            {"MinDistanceMm": _fmt(distance), "SurfacePoints": str(len(self.state.surface))},
        )

    def stop_surface_sampling(self) -> Outcome:
        if self._sampling_min_distance is None:
            raise CommandFailed("surface sampling is not running")
        self._sampling_min_distance = None
        count = len(self.state.surface)
        return Outcome(f"surface sampling stopped: {count} surface points", {"SurfacePoints": str(count)})

    def _on_pose(self, pose: Pose) -> None:
        if self.session is None or pose.name != self.state.pointer or not pose.valid:
            return
        if self._pivot is not None:
            self._pivot.offer(pose.matrix)
        distance = self._sampling_min_distance
        if distance is None or not self._has_tip:
            return
        reference = self.poses.latest(self.state.reference)
        if (
            reference is None
            or not reference.valid
            or abs(pose.arrival - reference.arrival) > self.poses.max_age_s
        ):
            return
        tip = self._tip(pose.matrix)
        if not far_from_all(tip, [p.position for p in self.state.surface], distance):
            return
        try:
            self._commit(
                {
                    "type": "surface_point_collected",
                    "position": [float(v) for v in tip],
                    "frames": 1,
                    "spread_mm": 0,
                }
            )
        except CommandFailed as exc:
            logger.error("surface sampling stopped: %s", exc)
            self._sampling_min_distance = None
            return
        self._outputs_changed()

    def delete_point(self, group: str, index: int) -> Outcome:
        if group not in GROUPS:
            raise CommandFailed(f"Group must be one of {', '.join(GROUPS)}, got '{group}'")
        if group == LANDMARKS:
            if index not in self.state.landmarks:
                have = sorted(self.state.landmarks)
                raise CommandFailed(f"landmark {index} has not been collected (collected: {have or 'none'})")
        elif not 1 <= index <= len(self.state.surface):
            raise CommandFailed(f"surface point {index} does not exist (have {len(self.state.surface)})")
        self._commit({"type": "point_deleted", "group": group, "index": index})
        self._write_outputs()
        self._outputs_changed()
        return Outcome(
            f"{group} point {index} deleted",
            {"Landmarks": str(len(self.state.landmarks)), "SurfacePoints": str(len(self.state.surface))},
        )

    def clear_points(self, group: str) -> Outcome:
        if group not in (*GROUPS, "All"):
            raise CommandFailed(f"Group must be one of {', '.join(GROUPS)}, All; got '{group}'")
        self._commit({"type": "points_cleared", "group": group})
        self._write_outputs()
        self._outputs_changed()
        return Outcome(
            f"{group} points cleared",
            {"Landmarks": str(len(self.state.landmarks)), "SurfacePoints": str(len(self.state.surface))},
        )

    # -- registration ------------------------------------------------------------------------
    def _landmark_pairs(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        planned = self.state.planned
        if planned is None:
            raise CommandFailed("no planned landmarks loaded")
        indices = sorted(self.state.landmarks)
        measured = np.array([self.state.landmarks[i].position for i in indices], dtype=float).reshape(-1, 3)
        targets = np.array([planned.positions[i - 1] for i in indices], dtype=float).reshape(-1, 3)
        return indices, measured, targets

    async def register_landmarks(self) -> Outcome:
        from registration_service.algorithms import RegistrationInputError, register_paired_points
        from registration_service.report import build_report

        indices, measured, targets = self._landmark_pairs()
        if len(indices) < 3:
            raise CommandFailed(
                f"landmark registration needs at least 3 collected landmarks, have {len(indices)}"
            )
        labels = [self.state.planned.labels[i - 1] for i in indices] if self.state.planned else []
        started = time.perf_counter()
        try:
            result = await asyncio.to_thread(
                register_paired_points, measured, targets, fle_mm=self.config.registration.fle_mm
            )
            section = build_report(landmark=result, landmark_labels=labels)["landmark_registration"]
        except (RegistrationInputError, ValueError) as exc:
            raise CommandFailed(f"landmark registration refused: {exc}") from exc
        section["landmark_indices"] = indices
        section["timing_ms"] = (time.perf_counter() - started) * 1000.0
        fre = float(result.fre_rms_mm)
        residuals = [float(r) for r in result.residuals_mm]
        metadata = {
            "FRE": _fmt(fre),
            "RegistrationRMS": _fmt(fre),
            "RegistrationStatus": result.status,
            "Residuals": " ".join(_fmt(r) for r in residuals),
            "LandmarkIndices": " ".join(str(i) for i in indices),
            "Warnings": "; ".join(result.warnings),
        }
        if result.expected_tre_mm is not None:
            metadata["ExpectedTRE"] = _fmt(result.expected_tre_mm)
        if result.status != "ok":
            self._commit({"type": "registration_failed", "step": "landmarks", "result": section})
            self._write_outputs()
            self._outputs_changed()
            raise CommandFailed(
                f"landmark registration failed: FRE {fre:.2f} mm; {'; '.join(result.warnings)}", metadata
            )
        self._commit({"type": "landmark_registration", "result": section})
        self._write_outputs()
        self._outputs_changed()
        worst = int(np.argmax(residuals))
        text = (
            f"landmark registration ok: FRE {fre:.2f} mm RMS over {len(indices)} landmarks, "
            f"max residual {residuals[worst]:.2f} mm (landmark {indices[worst]})"
        )
        if result.warnings:
            text += "; " + "; ".join(result.warnings)
        return Outcome(text, metadata)

    async def register_surface(self, max_iterations: int | None, options: dict[str, Any]) -> Outcome:
        from registration_service.algorithms import RegistrationInputError, register_surface
        from registration_service.report import build_report, format_error_table

        if self._sampling_min_distance is not None:
            raise CommandFailed("surface sampling running: StopSurfaceSampling before RegisterSurface")
        landmark = self.state.landmark_result
        if landmark is None or landmark.get("status") != "ok":
            raise CommandFailed(
                "surface registration starts from the landmark result: run RegisterLandmarks first"
            )
        if len(self.state.surface) < 3:
            raise CommandFailed(
                f"surface registration needs at least 3 surface points, have {len(self.state.surface)}"
            )
        model = self.prepared_model()
        _, measured, targets = self._landmark_pairs()
        surface = np.array([p.position for p in self.state.surface], dtype=float)
        iterations = max_iterations or self.config.registration.max_iterations
        noise = float(options.pop("tracker_noise_mm", self.config.registration.tracker_noise_mm))
        landmark_error = float(options.pop("landmark_error_mm", self.config.registration.fle_mm))
        options.setdefault("landmarks_on_surface", self.config.registration.landmarks_on_surface)
        started = time.perf_counter()
        try:
            result = await asyncio.to_thread(
                lambda: register_surface(
                    model,
                    surface,
                    measured,
                    targets,
                    initial=np.asarray(landmark["matrix"], dtype=float),
                    tracker_noise_mm=noise,
                    landmark_error_mm=landmark_error,
                    max_iterations=iterations,
                    **options,
                )
            )
            section = build_report(surface=result)["surface_registration"]
        except (RegistrationInputError, ValueError, TypeError) as exc:
            raise CommandFailed(f"surface registration refused: {exc}") from exc
        section["timing_ms"] = (time.perf_counter() - started) * 1000.0
        section["algorithm_timing_ms"] = {str(k): float(v) for k, v in result.timing_ms.items()}
        section["options"] = {
            "max_iterations": iterations,
            "tracker_noise_mm": noise,
            "landmark_error_mm": landmark_error,
            **options,
        }
        trial = self.state.copy()
        trial.surface_result = section
        trial.points_changed_since_registration = False
        table = format_error_table(session_report(trial, self.config))
        stats = section["surface_distance_mm"]
        metadata = {
            "RegistrationStatus": result.status,
            "RegistrationRMS": _fmt(stats["rms"]),
            "SurfaceDistanceMean": _fmt(stats["mean"]),
            "SurfaceDistanceMax": _fmt(stats["max"]),
            "FRE": _fmt(result.fre_rms_mm),
            "ExpectedTRE": _fmt(result.expected_tre_mm),
            "Iterations": str(result.iterations),
            "Converged": "1" if result.converged else "0",
            "Outliers": " ".join(str(i + 1) for i in result.outlier_indices),
            "ErrorTable": table,
            "Warnings": "; ".join(result.warnings),
        }
        headline = (
            f"{result.iterations} iterations, {'converged' if result.converged else 'NOT converged'}; "
            f"surface distance mean {stats['mean']:.2f} rms {stats['rms']:.2f} max {stats['max']:.2f} mm; "
            f"landmark FRE {result.fre_rms_mm:.2f} mm; expected TRE {result.expected_tre_mm:.2f} mm"
        )
        if result.outlier_indices:
            headline += f"; outliers {metadata['Outliers']}"
        if result.status != "ok":
            self._commit({"type": "registration_failed", "step": "surface", "result": section})
            self._write_outputs()
            self._outputs_changed()
            raise CommandFailed(
                f"surface registration failed: {headline}; {'; '.join(result.warnings)}\n{table}", metadata
            )
        self._commit({"type": "surface_registration", "result": section})
        self._write_outputs()
        self._outputs_changed()
        warn = ("; " + "; ".join(result.warnings)) if result.warnings else ""
        return Outcome(f"surface registration ok: {headline}{warn}\n{table}", metadata)

    async def check_plan(self) -> Outcome:
        from registration_service.algorithms import RegistrationInputError, check_plan

        planned = self.state.planned
        if planned is None:
            raise CommandFailed("no planned landmarks loaded")
        model = self.prepared_model()
        try:
            result = await asyncio.to_thread(
                check_plan, model, planned.positions, fle_mm=self.config.registration.fle_mm
            )
        except RegistrationInputError as exc:
            raise CommandFailed(f"plan check refused: {exc}") from exc
        summary = to_jsonable(result)
        summary.pop("expected_tre_per_target_mm", None)
        warnings = [str(w) for w in summary.get("warnings") or []]
        status = str(summary.get("status", "ok"))
        metadata = {
            "ExpectedTRE": _fmt(float(result.expected_tre_mm)),
            "ExpectedTREMax": _fmt(float(result.expected_tre_max_mm)),
            "PlanStatus": status,
            "Warnings": "; ".join(warnings),
        }
        text = (
            f"plan of {len(planned.labels)} landmarks: expected TRE {result.expected_tre_mm:.2f} mm at the model "
            f"centre, {result.expected_tre_max_mm:.2f} mm worst over the model (FLE {self.config.registration.fle_mm:g} mm)"
        )
        if warnings:
            text += "; " + "; ".join(warnings)
        if status != "ok":
            raise CommandFailed(f"plan check failed: {text}", metadata)
        self._commit({"type": "plan_checked", "result": summary})
        self._outputs_changed()
        return Outcome(text, metadata)

    # -- pivot calibration -------------------------------------------------------------------
    def start_pivot(self) -> Outcome:
        if pointer_is_tip(self.state.pointer):
            raise CommandFailed(
                f"pointer {self.state.pointer} is already the tip: select the marker transform "
                "(SelectTools Pointer=StylusToReference) to calibrate"
            )
        if self._pivot is not None:
            raise CommandFailed("pivot calibration already running")
        if self._sampling_min_distance is not None:
            raise CommandFailed("surface sampling running: StopSurfaceSampling first")
        pointer, _ = self.tool_states()
        if not pointer.valid:
            raise CommandFailed(f"cannot start pivot calibration: {pointer.reason}")
        self._pivot = PivotRecorder()
        return Outcome(
            f"pivot calibration started on {self.state.pointer}: pivot the stylus about its tip",
            {"Pointer": self.state.pointer},
        )

    async def stop_pivot(self) -> Outcome:
        from registration_service.algorithms import RegistrationInputError, pivot_calibration

        recorder = self._pivot
        if recorder is None:
            raise CommandFailed("pivot calibration is not running: StartPivotCalibration first")
        # A refused or failed fit changes nothing: recording goes on, so the user can pivot more and stop again.
        poses = np.array(recorder.poses, dtype=float).reshape(-1, 4, 4)
        try:
            result = await asyncio.to_thread(pivot_calibration, poses)
        except RegistrationInputError as exc:
            raise CommandFailed(
                f"pivot calibration refused ({len(poses)} poses of {recorder.frames_seen} frames): {exc}; "
                "the previous tip calibration is kept and recording continues"
            ) from exc
        rmse = float(result.rmse_mm)
        metadata = {
            "PivotRMSE": _fmt(rmse),
            "Poses": str(len(poses)),
            "StylusTipToStylus": " ".join(_fmt(v) for v in np.asarray(result.matrix).ravel()),
            "Warnings": "; ".join(result.warnings),
        }
        if result.status != "ok":
            raise CommandFailed(
                f"pivot calibration failed (RMSE {rmse:.2f} mm, {len(poses)} poses): {'; '.join(result.warnings)}; "
                "the previous tip calibration is kept and recording continues",
                metadata,
            )
        self._pivot = None
        self._commit(
            {
                "type": "tip_calibration_set",
                "matrix": _matrix_list(result.matrix),
                "source": "pivot",
                "pivot": {"rmse_mm": rmse, "poses": len(poses), "warnings": list(result.warnings)},
            }
        )
        self._outputs_changed()
        t = np.asarray(result.matrix)[:3, 3]
        return Outcome(
            f"pivot calibration ok: tip at ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) mm in {self.state.pointer}, "
            f"RMSE {rmse:.2f} mm over {len(poses)} poses",
            metadata,
        )

    # -- reporting ---------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        return session_report(self.state, self.config)

    def report_json(self, report: dict[str, Any] | None = None) -> str:
        return json.dumps(self.report() if report is None else report, allow_nan=False)

    def status(self) -> Outcome:
        pointer, reference = self.tool_states()
        state = self.state
        planned = 0 if state.planned is None else len(state.planned.labels)
        collected = sorted(state.landmarks)
        metadata = {
            "Session": state.session_id,
            "Step": state.step,
            "Pointer": state.pointer,
            "PointerValid": "1" if pointer.valid else "0",
            "Reference": state.reference,
            "ReferenceValid": "1" if reference.valid else "0",
            "TrackerConnected": "1" if self.tracker_connected() else "0",
            "ToolsSeen": ",".join(self.poses.names()),
            "PlannedLandmarks": str(planned),
            "Landmarks": str(len(collected)),
            "LandmarkIndices": " ".join(str(i) for i in collected),
            "SurfacePoints": str(len(state.surface)),
            "Model": state.model.source if state.model else "",
            "TipCalibration": state.tip_calibration_source or "none",
            "SurfaceSampling": "1" if self._sampling_min_distance is not None else "0",
            "PivotCalibration": "1" if self._pivot is not None else "0",
            "RegistrationStale": "1"
            if state.points_changed_since_registration and state.reference_to_ras is not None
            else "0",
            "SessionDir": str(self.session.folder) if self.session else "",
        }
        tools = ", ".join(f"{tool.name} OK" if tool.valid else tool.reason for tool in (pointer, reference))
        return Outcome(
            f"step {state.step}; {len(collected)}/{planned} landmarks, {len(state.surface)} surface points; {tools}",
            metadata,
        )

    def reset(self) -> Outcome:
        if self.session is None:
            raise CommandFailed("no session")
        old = self.session
        try:
            new = self.store.create(self._defaults())
        except (OSError, RuntimeError) as exc:
            raise CommandFailed(f"could not create a new session: {exc}") from exc
        # Keep the inputs and a pivot calibration across sessions: same patient model, plan and stylus.
        model, planned = old.state.model, old.state.planned
        self._write_outputs()  # the closing session's files show its final state
        pivot = (
            (old.state.tip_calibration, old.state.pivot_result)
            if old.state.tip_calibration_source == "pivot"
            else None
        )
        try:
            old.close(finished=True)
        except (OSError, RuntimeError) as exc:
            logger.error("closing session %s: %s", old.folder, exc)
        self.session = new
        self._sampling_min_distance = None
        self._pivot = None
        self._prepared = None
        try:
            if model is not None:
                self.set_model(model.vertices, model.triangles, model.source)
            if planned is not None:
                self.set_planned(list(planned.labels), planned.positions, planned.source)
            if pivot is not None and pivot[0] is not None:
                self._commit(
                    {
                        "type": "tip_calibration_set",
                        "matrix": _matrix_list(pivot[0]),
                        "source": "pivot",
                        "pivot": pivot[1],
                    }
                )
        except CommandFailed as exc:
            logger.error("carrying inputs into the new session: %s", exc)
        self._outputs_changed()
        return Outcome(
            f"new session {new.session_id} (previous {old.session_id} kept in {old.folder})",
            {"Session": new.session_id, "PreviousSession": old.session_id, "SessionDir": str(new.folder)},
        )

    def _write_outputs(self) -> None:
        """Report JSON, error table CSV, transform (.h5), markups and residual plot in the session folder."""
        if self.session is None:
            return
        try:
            from registration_service.outputs import write_session_outputs

            write_session_outputs(self.session.folder, self.state, self.report())
        except Exception:
            logger.exception("writing session outputs to %s failed", self.session.folder)


def to_jsonable(value: Any) -> Any:
    """Result objects (dataclasses, numpy) → plain JSON values; NaN/inf become None."""
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: to_jsonable(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not f.name.startswith("_") and f.repr is not False
        }
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if np.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return str(value)


BULKY_REPORT_KEYS = ("points", "inputs", "provenance", "failed_attempts", "plan_check")


def report_text(report: dict[str, Any], max_bytes: int | None = None, *, escaped: bool = False) -> str:
    """The report as JSON text; above ``max_bytes`` (counting XML escaping of quotes when ``escaped``)
    the bulky sections are left out and the report says so."""
    text = json.dumps(report, allow_nan=False)

    def size(t: str) -> int:
        return len(t.encode()) + (5 * t.count('"') if escaped else 0)

    if max_bytes is None or size(text) <= max_bytes:
        return text
    compact = {k: v for k, v in report.items() if k not in BULKY_REPORT_KEYS}
    compact["truncated"] = (
        f"left out to fit {max_bytes} bytes: {', '.join(BULKY_REPORT_KEYS)}; see the session folder"
    )
    return json.dumps(compact, allow_nan=False)


def pointer_is_tip(pointer: str) -> bool:
    """True when the pointer transform is already the tip (``…TipTo…``, e.g. StylusTipToReference)."""
    source, sep, _ = pointer.rpartition("To")
    return bool(sep) and source.endswith("Tip")


def frame_of(pointer: str) -> str:
    """The frame collected points live in: the ``To`` part of the pointer transform name."""
    _, sep, frame = pointer.rpartition("To")
    return frame if sep and frame else pointer


def session_report(state: SessionState, config: ServiceConfig) -> dict[str, Any]:
    """The report JSON (contract "The report", sections as report.build_report makes them) plus the
    session's inputs, collected points, tip calibration, plan check and failed attempts."""
    from registration_service.report import REPORT_SCHEMA, make_provenance

    landmark = state.landmark_result
    surface = state.surface_result
    warnings: list[str] = list(state.input_warnings)
    for section, prefix in ((landmark, "landmarks"), (surface, "surface")):
        if section:
            warnings += [f"{prefix}: {w}" for w in section.get("warnings", [])]
    stale = state.points_changed_since_registration and state.reference_to_ras is not None
    if stale:
        warnings.append("points changed since the last registration: register again")
    final = surface if surface is not None else landmark
    status = "ok" if final is not None and final.get("status") == "ok" else "failed"
    if final is None:
        warnings.append("no registration yet")
    expected = None
    for section in (surface, landmark):
        if section is not None and section.get("expected_tre_mm") is not None:
            expected = section["expected_tre_mm"]
            break
    timing: dict[str, float] = {
        "model_preparation": float(state.model.prepare_ms) if state.model else 0.0,
        "landmark_registration": float(landmark.get("timing_ms", 0.0)) if landmark else 0.0,
        "surface_registration": float(surface.get("timing_ms", 0.0)) if surface else 0.0,
    }
    if surface:
        for key, value in (surface.get("algorithm_timing_ms") or {}).items():
            timing[f"surface_{key}" if key in timing else str(key)] = float(value)
    planned = state.planned
    model = state.model
    files: dict[str, str] = {}
    if model is not None and Path(model.source).is_file():
        files["model"] = model.source
    if planned is not None and Path(planned.source).is_file():
        files["planned_landmarks"] = planned.source
    report: dict[str, Any] = {
        "schema": REPORT_SCHEMA,
        "status": status,
        "step": state.step,
        "reference_to_ras": None if state.reference_to_ras is None else _matrix_list(state.reference_to_ras),
        "landmark_registration": landmark,
        "surface_registration": surface,
        "expected_tre_mm": expected,
        "timing_ms": timing,
        "warnings": warnings,
        "session": {"id": state.session_id, "created": state.created, "stale": stale},
        "tools": {"pointer": state.pointer, "reference": state.reference},
        "tip_calibration": {
            "matrix": None if state.tip_calibration is None else _matrix_list(state.tip_calibration),
            "source": "tracker (pointer is a tip transform)"
            if pointer_is_tip(state.pointer)
            else (state.tip_calibration_source or None),
            "pivot": state.pivot_result,
        },
        "inputs": {
            "model": None
            if model is None
            else {"source": model.source, "vertices": len(model.vertices), "triangles": len(model.triangles)},
            "planned_landmarks": None
            if planned is None
            else {
                "source": planned.source,
                "labels": list(planned.labels),
                "positions_ras_mm": _matrix_list(planned.positions),
            },
        },
        "points": {
            "frame": frame_of(state.pointer),
            "landmarks": [_point_json(i, p) for i, p in sorted(state.landmarks.items())],
            "surface": [_point_json(i + 1, p) for i, p in enumerate(state.surface)],
        },
        "plan_check": state.plan_check,
        "failed_attempts": state.failed_attempts,
        "tracker_noise_mm": config.registration.tracker_noise_mm,
        "provenance": make_provenance(
            files=files,
            counts={
                "landmarks": len(state.landmarks),
                "surface_points": len(state.surface),
                "planned_landmarks": 0 if planned is None else len(planned.labels),
            },
            parameters={
                "fle_mm": config.registration.fle_mm,
                "tracker_noise_mm": config.registration.tracker_noise_mm,
                "max_iterations": config.registration.max_iterations,
                "collection": {
                    "min_frames": config.collection.min_frames,
                    "window_s": config.collection.window_s,
                    "max_spread_mm": config.collection.max_spread_mm,
                },
            },
        ),
    }
    return to_jsonable(report)


def _point_json(index: int, point: CollectedPoint) -> dict[str, Any]:
    return {
        "index": index,
        "position": [float(v) for v in point.position],
        "spread_mm": point.spread_mm,
        "frames": point.frames,
        "time": point.time,
    }
