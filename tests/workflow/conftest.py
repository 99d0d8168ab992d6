"""In-process workflow fixtures: a real Workflow on real algorithms and the bundled femur, with
stylus poses fed into its PoseBook the way the tracker subscriber feeds them."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from protocols.access import AccessSettings
from registration_service.config import (
    BUNDLED_DATA,
    BUNDLED_FEMUR,
    CollectionSettings,
    ServiceConfig,
)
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
    """Feeds StylusToReference and ReferenceToTracker frames at 100 Hz in real time, as the tracker
    subscriber does: the tip rests where it is put (with noise), moves with ``velocity``, or hides."""

    def __init__(self, book: PoseBook, seed: int = 3) -> None:
        self.book = book
        self.rng = np.random.default_rng(seed)
        self.orientation = Rotation.from_rotvec(np.radians([20.0, 10.0, 0.0])).as_matrix()
        self.tip = np.zeros(3)
        self.noise_mm = 0.1
        self.velocity = np.zeros(3)
        self.status = "OK"
        self.valid = True
        self.visible = True
        self.pivot_about: np.ndarray | None = None
        self.frames = 0

    def pose_for_tip(self, tip_in_reference: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        r = self.orientation if rotation is None else rotation
        pose = np.eye(4)
        pose[:3, :3] = r
        pose[:3, 3] = tip_in_reference - r @ TIP
        return pose

    def frame(self, dt: float) -> None:
        if not self.visible:
            return
        self.tip = self.tip + self.velocity * dt
        rotation = None
        if self.pivot_about is not None:
            rotation = Rotation.from_rotvec(np.radians(self.rng.uniform(-30, 30, 3))).as_matrix()
            self.tip = self.pivot_about
        noisy = self.tip + self.rng.normal(0.0, self.noise_mm / np.sqrt(3), 3)
        now = time.monotonic()
        self.book.update(POINTER, self.pose_for_tip(noisy, rotation), self.status, self.valid, now)
        self.book.update(REFERENCE, rigid((0, 0, 0), (0, 0, -1000)), "OK", True, now)
        self.frames += 1

    async def run(self, period_s: float = 0.01) -> None:
        while True:
            self.frame(period_s)
            await asyncio.sleep(period_s)

    def place_at_model_point(self, ras_point: np.ndarray) -> np.ndarray:
        """Rest the tip on a model point (RAS); returns the tip in the reference frame."""
        self.velocity = np.zeros(3)
        self.tip = (np.linalg.inv(TRUE_REFERENCE_TO_RAS) @ np.r_[ras_point, 1.0])[:3]
        return self.tip

    async def wait_frames(self, count: int) -> None:
        target = self.frames + count
        while self.frames < target:
            await asyncio.sleep(0.005)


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
        # 10 frames of the 100 Hz test stylus are 0.1 s; the rest is room for a loaded machine, where a guidance
        # computation in a worker thread slows the loop that feeds the frames
        collection=CollectionSettings(timeout_s=1.0),
        # The tests write their input files in tmp_path: the folder SetModel/SetPlannedLandmarks may read.
        access=AccessSettings(file_directories=(tmp_path, BUNDLED_DATA)),
    )


@pytest.fixture
def workflow(config: ServiceConfig) -> Iterator[Workflow]:
    flow = Workflow(config, PoseBook(config.collection.pose_max_age_s))
    flow.open()
    yield flow
    flow.close()


@pytest.fixture
async def stylus(workflow: Workflow) -> AsyncIterator[Stylus]:
    feeder = Stylus(workflow.poses)
    task = asyncio.get_running_loop().create_task(feeder.run())
    await feeder.wait_frames(2)
    yield feeder
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
