"""In-process workflow fixtures: a real Workflow on real algorithms and the bundled femur, with
stylus poses fed into its PoseBook the way the tracker subscriber feeds them."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from registration_service.config import BUNDLED_FEMUR, CollectionSettings, ServiceConfig
from registration_service.io.mesh import load_mesh
from registration_service.poses import PoseBook
from registration_service.workflow import Workflow

TIP = np.array([0.0, 0.0, -160.0])
POINTER, REFERENCE = "StylusToReference", "ReferenceToTracker"


def rigid(rotvec_deg: tuple[float, float, float], translation: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = translation
    return m


# The simulated patient: reference-frame points -> model RAS.
TRUE_REFERENCE_TO_RAS = rigid((10.0, -20.0, 35.0), (40.0, -25.0, 110.0))


class Stylus:
    """Feeds StylusToReference (and ReferenceToTracker) frames at 20 Hz with tracker-like noise."""

    def __init__(self, book: PoseBook, seed: int = 3) -> None:
        self.book = book
        self.rng = np.random.default_rng(seed)
        self.orientation = Rotation.from_rotvec(np.radians([20.0, 10.0, 0.0])).as_matrix()

    def pose_for_tip(self, tip_in_reference: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        r = self.orientation if rotation is None else rotation
        pose = np.eye(4)
        pose[:3, :3] = r
        pose[:3, 3] = tip_in_reference - r @ TIP
        return pose

    def hold_at_model_point(
        self, ras_point: np.ndarray, frames: int = 20, noise_mm: float = 0.1
    ) -> np.ndarray:
        """The stylus tip rests on a model point (RAS) for the last ``frames`` frames; returns the tip (reference)."""
        tip = (np.linalg.inv(TRUE_REFERENCE_TO_RAS) @ np.r_[ras_point, 1.0])[:3]
        self.hold(tip, frames, noise_mm)
        return tip

    def hold(
        self, tip: np.ndarray, frames: int = 20, noise_mm: float = 0.1, status: str = "OK", valid: bool = True
    ) -> None:
        now = time.monotonic()
        for i in range(frames):
            arrival = now - (frames - 1 - i) * 0.05
            pose = self.pose_for_tip(tip + self.rng.normal(0.0, noise_mm / np.sqrt(3), 3))
            self.book.update(POINTER, pose, status, valid, arrival)
            self.book.update(REFERENCE, rigid((0, 0, 0), (0, 0, -1000)), "OK", True, arrival)

    def sweep(self, start: np.ndarray, end: np.ndarray, frames: int = 20) -> None:
        now = time.monotonic()
        for i, tip in enumerate(np.linspace(start, end, frames)):
            arrival = now - (frames - 1 - i) * 0.05
            self.book.update(POINTER, self.pose_for_tip(tip), "OK", True, arrival)
            self.book.update(REFERENCE, np.eye(4), "OK", True, arrival)


@pytest.fixture(scope="session")
def femur_vertices() -> np.ndarray:
    return np.asarray(load_mesh(BUNDLED_FEMUR).vertices)


def spread_points(vertices: np.ndarray, count: int, first: int = 0) -> np.ndarray:
    """Farthest-point selection of ``count`` vertices."""
    chosen = [first]
    distance = np.linalg.norm(vertices - vertices[first], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(vertices - vertices[chosen[-1]], axis=1))
    return vertices[chosen]


@pytest.fixture
def config(tmp_path: Path) -> ServiceConfig:
    tip = np.eye(4)
    tip[:3, 3] = TIP
    return replace(
        ServiceConfig(),
        tip_calibration=tip,
        session_dir=tmp_path / "sessions",
        collection=CollectionSettings(timeout_s=0.3),
    )


@pytest.fixture
def workflow(config: ServiceConfig) -> Workflow:
    flow = Workflow(config, PoseBook(config.collection.pose_max_age_s))
    flow.open()
    yield flow
    flow.close()


@pytest.fixture
def stylus(workflow: Workflow) -> Stylus:
    return Stylus(workflow.poses)
