"""Inputs of a session: the bone model and the planned landmarks, from files, Slicer or the config."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from registration_service.workflow.base import WorkflowBase
from registration_service.workflow.common import CommandFailed, Outcome, matrix_list

logger = logging.getLogger(__name__)

MAX_MODEL_VERTICES = 2_000_000
MAX_PLANNED_LANDMARKS = 200
#: No coordinate of a model or planned point may lie farther than this from the origin (mm): 10 m holds
#: any scanner or tracker space; a larger value is a unit or export error (or 3e38), never a position.
MAX_COORDINATE_MM = 10_000.0
#: A model or plan file larger than this is refused before it is read.
MAX_INPUT_FILE_BYTES = 512 * 1024 * 1024


class ConfiguredInputError(RuntimeError):
    """A model or plan named in the config could not be loaded at start-up; the message says why."""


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
    _check_range(v, what, "vertex")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) < 1:
        raise CommandFailed(f"{what}: needs at least one triangle as (M, 3), got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise CommandFailed(f"{what}: triangle indices must be integers")
    if t.min() < 0 or t.max() >= len(v):
        raise CommandFailed(f"{what}: triangle index out of range 0..{len(v) - 1}")
    return v, t.astype(np.int64)


def _check_range(values: np.ndarray, what: str, kind: str) -> None:
    largest = float(np.abs(values).max()) if values.size else 0.0
    if largest > MAX_COORDINATE_MM:
        row = int(np.argmax(np.abs(values).max(axis=1)))
        raise CommandFailed(
            f"{what}: {kind} {row + 1} has a coordinate of {largest:.6g} mm; coordinates must lie within "
            f"±{MAX_COORDINATE_MM:g} mm (is the file in metres, or corrupt?)"
        )


@dataclass(frozen=True)
class ModelInput:
    """A model checked and prepared for registration, not yet part of the session.

    Built by :meth:`InputSteps.read_model_file` / :meth:`InputSteps.prepare_model_input`, which change
    nothing and may run on a worker thread (large models take seconds); committed on the event loop by
    :meth:`InputSteps.commit_model`.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    source: str
    note: str
    prepared: Any
    prepare_ms: float


def validate_planned(labels: list[str], positions: np.ndarray, what: str) -> tuple[list[str], np.ndarray]:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise CommandFailed(f"{what}: needs at least 3 points as (N, 3), got shape {p.shape}")
    if len(p) > MAX_PLANNED_LANDMARKS:
        raise CommandFailed(f"{what}: {len(p)} points exceeds the limit of {MAX_PLANNED_LANDMARKS}")
    if not np.all(np.isfinite(p)):
        raise CommandFailed(f"{what}: coordinates contain NaN or infinity")
    _check_range(p, what, "point")
    if len(labels) != len(p):
        raise CommandFailed(f"{what}: {len(labels)} labels for {len(p)} points")
    names = [label or f"L{i + 1}" for i, label in enumerate(labels)]
    return names, p


class InputSteps(WorkflowBase):
    """SetModel, SetPlannedLandmarks and their OpenIGTLink equivalents."""

    def load_configured_inputs(self, only_missing: bool = False) -> None:
        """Load the config's model and planned landmarks (with ``only_missing``: those the session lacks).

        Raises :class:`ConfiguredInputError` naming the file and the problem: a service whose configured
        inputs cannot be loaded must not run as if it had them.
        """
        if self.config.model_file is not None and not (only_missing and self.state.model is not None):
            try:
                self.set_model_file(str(self.config.model_file), confine=False)
            except CommandFailed as exc:
                raise ConfiguredInputError(f"configured model cannot be loaded: {exc}") from exc
        if self.config.planned_landmarks_file is not None and not (
            only_missing and self.state.planned is not None
        ):
            try:
                self.set_planned_file(str(self.config.planned_landmarks_file), confine=False)
            except CommandFailed as exc:
                raise ConfiguredInputError(f"configured planned landmarks cannot be loaded: {exc}") from exc

    def missing_configured_inputs(self) -> list[str]:
        """What the config asks for that the session does not hold (for the health check)."""
        missing = []
        if self.config.model_file is not None and self.state.model is None:
            missing.append(f"model {self.config.model_file}")
        if self.config.planned_landmarks_file is not None and self.state.planned is None:
            missing.append(f"planned landmarks {self.config.planned_landmarks_file}")
        return missing

    def set_model_file(self, path: str, confine: bool = True) -> Outcome:
        return self.commit_model(self.read_model_file(path, confine))

    def read_model_file(self, path: str, confine: bool = True) -> ModelInput:
        """Load, check and prepare a model file (changes nothing; safe on a worker thread)."""
        from registration_service.io.mesh import load_mesh

        file = self.input_file(path, "model", confine)
        try:
            mesh = load_mesh(file)
        except (ValueError, OSError) as exc:
            raise CommandFailed(f"model file {file} cannot be used: {exc}") from exc
        warning = (
            ""
            if mesh.space_declared
            else f"; {file.name} declares no coordinate system, read as {mesh.source_space}"
        )
        return self.prepare_model_input(
            np.asarray(mesh.vertices), np.asarray(mesh.triangles), str(file), warning
        )

    def input_file(self, path: str, what: str, confine: bool = True) -> Path:
        """The file a SetModel / SetPlannedLandmarks command names, resolved; CommandFailed if unusable.

        With ``confine`` (every command; not the config's own files) it must lie in one of the configured
        folders once symlinks are resolved. That is checked before anything else, with one answer for
        every path outside, so a reply never tells whether such a path exists.
        """
        try:
            file = Path(path).expanduser().resolve()
        except (OSError, RuntimeError, ValueError):
            raise CommandFailed(f"{what} file {path!r} is not a usable path") from None
        if confine:
            folders = self.config.file_directories
            if not any(file.is_relative_to(folder) for folder in folders):
                raise CommandFailed(
                    f"{what} file {path!r} is not in a folder this service may read files from "
                    f"({', '.join(str(f) for f in folders)}; access.file_directories, --file-dir); nothing was read"
                )
        try:
            if not file.is_file():
                raise CommandFailed(f"{what} file not found: {file}")
            size = file.stat().st_size
        except (OSError, ValueError):
            raise CommandFailed(f"{what} file not found: {file}") from None
        if size > MAX_INPUT_FILE_BYTES:
            raise CommandFailed(f"{what} file {file} is {size} bytes; the limit is {MAX_INPUT_FILE_BYTES}")
        return file

    def set_model(self, vertices: np.ndarray, triangles: np.ndarray, source: str, note: str = "") -> Outcome:
        return self.commit_model(self.prepare_model_input(vertices, triangles, source, note))

    def prepare_model_input(
        self, vertices: np.ndarray, triangles: np.ndarray, source: str, note: str = ""
    ) -> ModelInput:
        """Check and prepare a model (changes nothing; safe on a worker thread)."""
        v, t = validate_mesh(vertices, triangles, f"model from {source}")
        started = time.perf_counter()
        prepared = None if self._is_current_model(v, t) else self._prepare(v, t, source)
        return ModelInput(v, t, source, note, prepared, (time.perf_counter() - started) * 1000.0)

    def _is_current_model(self, v: np.ndarray, t: np.ndarray) -> bool:
        current = self.state.model
        return (
            current is not None
            and current.vertices.shape == v.shape
            and current.triangles.shape == t.shape
            and np.array_equal(current.vertices, v)
            and np.array_equal(current.triangles, t)
        )

    def commit_model(self, model: ModelInput) -> Outcome:
        """Make a prepared model the session's model (journaled first)."""
        v, t, source = model.vertices, model.triangles, model.source
        if self._is_current_model(v, t):
            # Slicer re-pushes a node on every modification: the same model again changes nothing.
            return Outcome(
                f"model from {source} unchanged ({len(v)} vertices, {len(t)} triangles)",
                {"ModelVertices": str(len(v)), "ModelTriangles": str(len(t)), "Unchanged": "1"},
            )
        prepared = model.prepared if model.prepared is not None else self._prepare(v, t, source)
        assert self.session is not None
        if self._sampling_min_distance is not None or self._pivot is not None:
            raise CommandFailed("stop surface sampling / pivot calibration before changing the model")
        try:
            name = self.session.write_side_file("model", vertices=v, triangles=t)
        except OSError as exc:
            raise CommandFailed(f"could not save the model in the session folder: {exc}") from exc
        try:
            self._commit(
                {
                    "type": "model_set",
                    "source": source,
                    "file": name,
                    "vertices": len(v),
                    "triangles": len(t),
                    "prepare_ms": model.prepare_ms,
                }
            )
        except CommandFailed:
            self.session.remove_side_file(name)
            raise
        self._prepared = (id(self.state.model), prepared)
        self._write_outputs()
        self._outputs_changed()
        return Outcome(
            f"model {source}: {len(v)} vertices, {len(t)} triangles{model.note}",
            {"ModelVertices": str(len(v)), "ModelTriangles": str(len(t))},
        )

    def set_planned_file(self, path: str, confine: bool = True) -> Outcome:
        labels, positions, source = self.read_planned_file(path, confine)
        return self.set_planned(labels, positions, source)

    def read_planned_file(self, path: str, confine: bool = True) -> tuple[list[str], np.ndarray, str]:
        """(labels, positions, source) of a planned-landmarks file (changes nothing; safe on a thread)."""
        from registration_service.io.points import load_points

        file = self.input_file(path, "planned landmarks", confine)
        try:
            points = load_points(file)
        except (ValueError, OSError) as exc:
            raise CommandFailed(f"planned landmarks file {file} cannot be used: {exc}") from exc
        return list(points.labels), np.asarray(points.positions), str(file)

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
        self._commit({"type": "planned_set", "source": source, "labels": names, "positions": matrix_list(p)})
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
