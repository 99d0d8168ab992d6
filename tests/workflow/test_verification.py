"""Verification after registration (contract "Additions/Verification"): VerifyPoint, SetCheckpoint,
VerifyCheckpoint (journaled, in GetStatus and the report), and the live StylusTipToRas."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from registration_service.poses import Pose
from registration_service.session import JOURNAL_NAME
from registration_service.workflow import Workflow

from .conftest import POINTER, TRUE_REFERENCE_TO_RAS, Stylus, rigid, spread_points
from .test_workflow import collect_all, run, snapshot, write_plan


async def _registered(workflow: Workflow, stylus: Stylus, vertices: np.ndarray, tmp_path: Path) -> np.ndarray:
    planned = spread_points(vertices, 5)
    surface = spread_points(vertices, 25, first=7)[5:]
    assert (await run(workflow, "SetPlannedLandmarks", File=write_plan(tmp_path / "plan.csv", planned))).ok
    await collect_all(workflow, stylus, planned, surface)
    assert (await run(workflow, "RegisterLandmarks")).ok
    result = await run(workflow, "RegisterSurface")
    assert result.ok, result.message
    await stylus.wait_frames(3)  # writing the session files held the loop: let fresh poses arrive
    return planned


def _outward(workflow: Workflow, index: int, mm: float) -> np.ndarray:
    """``mm`` along the outward vertex normal from model vertex ``index``."""
    model = workflow.prepared_model()
    return np.asarray(model.vertices[index] + mm * model.vertex_normals[index])


async def test_verification_needs_a_registration(workflow: Workflow, stylus: Stylus) -> None:
    before = snapshot(workflow)
    for name in ("VerifyPoint", "SetCheckpoint", "VerifyCheckpoint"):
        reply = await run(workflow, name)
        assert not reply.ok and "no registration yet" in reply.message, (name, reply.message)
    assert snapshot(workflow) == before


async def test_verify_point_reports_the_distance_to_the_surface_and_to_a_landmark(
    workflow: Workflow, stylus: Stylus, femur_vertices: np.ndarray, tmp_path: Path
) -> None:
    planned = await _registered(workflow, stylus, femur_vertices, tmp_path)
    stylus.place_at_model_point(femur_vertices[1234])
    on_bone = await run(workflow, "VerifyPoint")
    assert on_bone.ok, on_bone.message
    assert abs(float(on_bone.metadata["SurfaceDistanceMm"])) < 0.5
    assert "model surface" in on_bone.message
    # a tip lifted 3 mm off the bone reads about +3 mm (positive outside)
    stylus.place_at_model_point(_outward(workflow, 1234, 3.0))
    lifted = await run(workflow, "VerifyPoint")
    assert 2.0 < float(lifted.metadata["SurfaceDistanceMm"]) < 3.5, lifted.message
    assert "outside" in lifted.message
    # at a planned landmark, with its label: the distance to it too
    stylus.place_at_model_point(planned[1])
    at_landmark = await run(workflow, "VerifyPoint", Label="L2")
    assert at_landmark.ok and float(at_landmark.metadata["LandmarkDistanceMm"]) < 0.6
    assert "from planned landmark L2" in at_landmark.message
    before = snapshot(workflow)
    wrong = await run(workflow, "VerifyPoint", Label="L99")
    assert not wrong.ok and "not a planned landmark" in wrong.message
    assert not (await run(workflow, "VerifyPoint", Colour="red")).ok
    assert snapshot(workflow) == before
    # journaled and in the report
    assert workflow.session is not None
    journal = (workflow.session.folder / JOURNAL_NAME).read_text()
    assert journal.count('"point_verified"') == 3
    results = workflow.report()["verification"]["results"]
    assert [r["kind"] for r in results] == ["point"] * 3 and results[2]["label"] == "L2"


async def test_a_bumped_reference_is_caught_by_the_checkpoint(
    workflow: Workflow, stylus: Stylus, femur_vertices: np.ndarray, tmp_path: Path
) -> None:
    await _registered(workflow, stylus, femur_vertices, tmp_path)
    divot = femur_vertices[1222]
    stylus.place_at_model_point(divot)
    assert not (await run(workflow, "VerifyCheckpoint")).ok  # none set yet
    set_reply = await run(workflow, "SetCheckpoint", Label="Screw")
    assert set_reply.ok, set_reply.message
    same = await run(workflow, "VerifyCheckpoint")
    assert same.ok and same.metadata["Moved"] == "0", same.message
    assert float(same.metadata["DistanceMm"]) < 0.5
    # The reference is knocked by 2 mm on the bone: the same bone point now reads elsewhere in the reference frame.
    bump = rigid((0.0, 0.0, 0.0), (2.0, 0.0, 0.0))
    stylus.tip = (bump @ np.r_[stylus.tip, 1.0])[:3]
    await stylus.wait_frames(3)
    moved = await run(workflow, "VerifyCheckpoint", Label="Screw")
    assert moved.ok and moved.metadata["Moved"] == "1", moved.message
    assert "the reference may have moved: re-register" in moved.message
    status = await run(workflow, "GetStatus")
    assert "the reference may have moved" in status.metadata["VerificationWarnings"]
    assert "the reference may have moved" in status.message
    report = workflow.report()
    assert any("the reference may have moved" in w for w in report["warnings"])
    assert report["verification"]["checkpoints"]["Screw"]["position_ras"]
    # touched where it now is (the reference put back): the warning clears
    stylus.tip = (np.linalg.inv(bump) @ np.r_[stylus.tip, 1.0])[:3]
    await stylus.wait_frames(3)
    back = await run(workflow, "VerifyCheckpoint", Label="Screw")
    assert back.metadata["Moved"] == "0"
    assert (await run(workflow, "GetStatus")).metadata["VerificationWarnings"] == ""
    assert not (await run(workflow, "VerifyCheckpoint", Label="Nope")).ok


async def test_checkpoints_survive_a_restart(
    workflow: Workflow, stylus: Stylus, femur_vertices: np.ndarray, tmp_path: Path, config
) -> None:
    await _registered(workflow, stylus, femur_vertices, tmp_path)
    stylus.place_at_model_point(femur_vertices[1222])
    assert (await run(workflow, "SetCheckpoint")).ok
    workflow.close()
    from registration_service.poses import PoseBook

    again = Workflow(config, PoseBook(config.collection.pose_max_age_s))
    again.open()
    try:
        assert list(again.state.checkpoints) == ["Checkpoint"]
    finally:
        again.close()
    workflow.open()


async def test_live_tip_in_model_space_with_signed_distance(
    workflow: Workflow, stylus: Stylus, femur_vertices: np.ndarray, tmp_path: Path
) -> None:
    pose = stylus.pose_for_tip(stylus.tip)
    assert workflow.live_tip(Pose(POINTER, pose, "OK", True, 0.0)) is None  # no registration yet
    await _registered(workflow, stylus, femur_vertices, tmp_path)
    for mm in (0.0, 2.0):
        tip = stylus.place_at_model_point(_outward(workflow, 1400, mm))
        live = workflow.live_tip(Pose(POINTER, stylus.pose_for_tip(tip), "OK", True, 0.0))
        assert live is not None
        matrix, distance = live
        truth = _outward(workflow, 1400, mm)
        assert np.linalg.norm(matrix[:3, 3] - truth) < 0.5
        assert abs(distance - mm) < 0.5
    inside = stylus.place_at_model_point(_outward(workflow, 1400, -2.0))
    live = workflow.live_tip(Pose(POINTER, stylus.pose_for_tip(inside), "OK", True, 0.0))
    assert live is not None and live[1] < -1.0  # negative inside the bone
    assert workflow.live_tip(Pose(POINTER, pose, "MISSING", False, 0.0)) is None
    assert np.allclose(TRUE_REFERENCE_TO_RAS[3], [0, 0, 0, 1])
