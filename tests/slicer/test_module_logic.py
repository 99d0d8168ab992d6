"""The Slicer module's decisions, outside Slicer (Slicer itself cannot run here): connectors, transform tree,
URLs, and that the model it loads from the panel is read by Slicer's model reader in the service's RAS."""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT

MODULE_DIR = ROOT / "slicer" / "NavregPanel"


@pytest.fixture
def plan() -> Iterator[object]:
    sys.path.insert(0, str(MODULE_DIR))
    try:
        from NavregPanelLib import plan as module

        yield module
    finally:
        sys.path.remove(str(MODULE_DIR))


def test_two_client_connectors_added_once(plan: object) -> None:
    specs = plan.connector_specs("127.0.0.1")  # type: ignore[attr-defined]
    assert [(s.host, s.port) for s in specs] == [("127.0.0.1", 18944), ("127.0.0.1", 18945)]
    assert plan.connectors_to_add(specs, []) == specs  # type: ignore[attr-defined]
    assert plan.connectors_to_add(specs, [("127.0.0.1", 18944)]) == specs[1:]  # type: ignore[attr-defined]
    assert plan.connectors_to_add(specs, [("127.0.0.1", 18944), ("127.0.0.1", 18945)]) == []  # type: ignore[attr-defined]


def test_reference_frame_nodes_go_under_the_registration_and_the_model_stays_in_ras(plan: object) -> None:
    for name in ("StylusToReference", "StylusTipToReference", "CollectedLandmarks", "SurfacePoints"):
        assert plan.parent_of(name) == "ReferenceToRas"  # type: ignore[attr-defined]
    for name in ("ReferenceToRas", "NavregModel", "StylusTipToRas", "ReferenceToTracker", "StylusToTracker"):
        assert plan.parent_of(name) is None  # type: ignore[attr-defined]
    assert plan.tip_parent({"StylusToReference", "StylusTipToReference"}) == "StylusTipToReference"  # type: ignore[attr-defined]
    assert plan.tip_parent({"StylusToReference"}) == "StylusToReference"  # type: ignore[attr-defined]
    assert plan.tip_parent(set()) is None  # type: ignore[attr-defined]


def test_urls(plan: object) -> None:
    assert plan.panel_url("127.0.0.1") == "http://127.0.0.1:18946/"  # type: ignore[attr-defined]
    assert plan.panel_url("::1", 9000) == "http://[::1]:9000/"  # type: ignore[attr-defined]
    assert plan.model_url("http://127.0.0.1:18946/") == "http://127.0.0.1:18946/model.ply"  # type: ignore[attr-defined]


def test_module_file_is_a_scripted_module_with_a_self_test() -> None:
    tree = ast.parse((MODULE_DIR / "NavregPanel.py").read_text())
    classes = {
        node.name: [b.id for b in node.bases if isinstance(b, ast.Name)]
        for node in tree.body
        if isinstance(node, ast.ClassDef)
    }
    assert classes["NavregPanel"] == ["ScriptedLoadableModule"]
    assert classes["NavregPanelWidget"] == ["ScriptedLoadableModuleWidget"]
    assert classes["NavregPanelLogic"] == ["ScriptedLoadableModuleLogic"]
    assert classes["NavregPanelTest"] == ["ScriptedLoadableModuleTest"]
    source = (MODULE_DIR / "NavregPanel.py").read_text()
    assert "qSlicerWebWidget" in source and "SetTypeClient" in source


def test_served_model_is_what_slicer_loads_in_the_service_space(tmp_path: Path) -> None:
    """The module saves /model.ply and loads it with Slicer's model reader: that reader (tests/io's transcription
    on VTK's readers) must give exactly the service's RAS vertices."""
    from registration_service.config import BUNDLED_FEMUR
    from registration_service.io.mesh import load_mesh, ply_text
    from tests.io.slicer_reference import slicer_model

    mesh = load_mesh(BUNDLED_FEMUR)
    path = tmp_path / "NavregModel.ply"
    path.write_text(ply_text(mesh.vertices, mesh.triangles))
    vertices, triangles, space, _ = slicer_model(path)
    assert space == "RAS"
    np.testing.assert_allclose(vertices, mesh.vertices, atol=1e-5)
    np.testing.assert_array_equal(triangles, mesh.triangles)
