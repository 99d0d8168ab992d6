"""Still-window collection, surface spacing, pivot pose selection, pose validity."""

from __future__ import annotations

import numpy as np
import pytest

from registration_service.collection import (
    CollectionRefused,
    PivotRecorder,
    TipSample,
    far_from_all,
    still_window_average,
)
from registration_service.config import CollectionSettings
from registration_service.poses import PoseBook

SETTINGS = CollectionSettings(min_frames=10, window_s=1.0, max_spread_mm=0.5)


def samples(positions: np.ndarray, rate_hz: float = 20.0, start: float = 100.0) -> list[TipSample]:
    return [TipSample(start + i / rate_hz, p) for i, p in enumerate(positions)]


def test_still_stylus_gives_the_mean() -> None:
    rng = np.random.default_rng(1)
    truth = np.array([10.0, -20.0, 30.0])
    window = samples(truth + rng.normal(0, 0.1, (20, 3)))
    point = still_window_average(window, now=window[-1].time, settings=SETTINGS)
    assert np.linalg.norm(point.position - truth) < 0.1
    assert point.frames == 20
    assert point.spread_mm < 0.3


def test_moving_stylus_is_refused_with_reason() -> None:
    track = np.linspace([0, 0, 0], [20, 0, 0], 20)  # 20 mm in one second
    window = samples(track)
    with pytest.raises(CollectionRefused, match="stylus moving"):
        still_window_average(window, now=window[-1].time, settings=SETTINGS)


def test_too_few_frames_is_refused() -> None:
    window = samples(np.zeros((5, 3)))
    with pytest.raises(CollectionRefused, match="only 5 valid frames"):
        still_window_average(window, now=window[-1].time, settings=SETTINGS)


def test_old_frames_do_not_count() -> None:
    window = samples(np.zeros((20, 3)), start=0.0)
    with pytest.raises(CollectionRefused, match="only 0 valid frames"):
        still_window_average(window, now=10.0, settings=SETTINGS)


def test_stylus_that_just_came_to_rest_uses_the_newest_frames() -> None:
    moving = np.linspace([0, 0, 0], [30, 0, 0], 10)
    resting = np.tile([50.0, 0.0, 0.0], (10, 1))
    window = samples(np.vstack([moving, resting]))
    point = still_window_average(window, now=window[-1].time, settings=SETTINGS)
    np.testing.assert_allclose(point.position, [50, 0, 0])
    assert point.frames == 10


def test_surface_spacing() -> None:
    existing = [np.array([0.0, 0, 0]), np.array([20.0, 0, 0])]
    assert not far_from_all(np.array([9.0, 0, 0]), existing, 10.0)
    assert far_from_all(np.array([10.0, 0, 0]), existing, 10.0)
    assert far_from_all(np.array([1.0, 0, 0]), [], 10.0)


def test_pivot_recorder_skips_static_poses() -> None:
    recorder = PivotRecorder(min_angle_deg=1.0, min_move_mm=1.0)
    pose = np.eye(4)
    assert recorder.offer(pose)
    assert not recorder.offer(pose)
    moved = pose.copy()
    moved[:3, 3] = [0, 0, 2]
    assert recorder.offer(moved)
    assert len(recorder.poses) == 2 and recorder.frames_seen == 3


def test_pose_book_validity_rules() -> None:
    book = PoseBook(max_age_s=0.5)
    assert not book.state("StylusToReference", 0.0).valid
    book.update("StylusToReference", np.eye(4), "OK", True, arrival=10.0)
    assert book.state("StylusToReference", 10.2).valid
    stale = book.state("StylusToReference", 10.8)
    assert not stale.valid and "not updated" in stale.reason
    book.update("StylusToReference", np.eye(4), "OUT_OF_VIEW", True, arrival=11.0)
    assert "OUT_OF_VIEW" in book.state("StylusToReference", 11.0).reason
    book.update("StylusToReference", np.eye(4), "OK", False, arrival=12.0)
    assert not book.state("StylusToReference", 12.0).valid
    nan = np.full((4, 4), np.nan)
    book.update("StylusToReference", nan, "OK", True, arrival=13.0)
    assert not book.state("StylusToReference", 13.0).valid
    assert [p.arrival for p in book.valid_history("StylusToReference")] == [10.0]
    book.update("StylusToReference", np.eye(4), "OK", True, arrival=14.5)
    assert [p.arrival for p in book.valid_history("StylusToReference")] == [14.5]  # last 3 s only
