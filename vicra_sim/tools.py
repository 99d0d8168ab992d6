"""The project's own passive tool definitions (not NDI geometries), shipped as configs/roms/*.rom.

Markers lie in the tool's y-z plane with normals along +x (the side that faces the sensor); the
stylus tip is on the tool's -z axis (see :data:`vicra_sim.scene.STYLUS_TIP_TO_STYLUS`).
"""

from __future__ import annotations

import numpy as np

from protocols.ndi import MAIN_TYPE_POINTER, MAIN_TYPE_REFERENCE, MAIN_TYPE_USER_DEFINED, ToolDefinition

MANUFACTURER = "NAVREG"

STYLUS_PART_NUMBER = "NAVREG-STYLUS-1"
REFERENCE_PART_NUMBER = "NAVREG-REF-1"
TOOL_PART_NUMBER = "NAVREG-TOOL-1"
DRILL_PART_NUMBER = "NAVREG-DRILL-1"

_NORMALS = np.tile([1.0, 0.0, 0.0], (4, 1))

STYLUS = ToolDefinition(
    markers=np.array([[0.0, 0.0, 0.0], [0.0, -30.0, 45.0], [0.0, 20.0, 85.0], [0.0, -10.0, 130.0]]),
    main_type=MAIN_TYPE_POINTER,
    subtype=1,  # fixed tip
    min_markers=3,
    max_marker_error_mm=0.75,
    part_number=STYLUS_PART_NUMBER,
    manufacturer=MANUFACTURER,
    marker_normals=_NORMALS,
)

REFERENCE = ToolDefinition(
    markers=np.array([[0.0, 0.0, 0.0], [0.0, 40.0, 20.0], [0.0, -10.0, 75.0], [0.0, -50.0, 35.0]]),
    main_type=MAIN_TYPE_REFERENCE,
    subtype=2,
    min_markers=3,
    max_marker_error_mm=0.75,
    part_number=REFERENCE_PART_NUMBER,
    manufacturer=MANUFACTURER,
    marker_normals=_NORMALS,
)

TOOL = ToolDefinition(
    markers=np.array([[0.0, 0.0, 0.0], [0.0, 55.0, 10.0], [0.0, 25.0, 60.0], [0.0, -30.0, 45.0]]),
    main_type=MAIN_TYPE_USER_DEFINED,
    subtype=2,
    min_markers=3,
    max_marker_error_mm=0.75,
    part_number=TOOL_PART_NUMBER,
    manufacturer=MANUFACTURER,
    marker_normals=_NORMALS,
)

# A second user-defined tool (a tracked drill); recognised only by its part number.
DRILL = ToolDefinition(
    markers=np.array([[0.0, 0.0, 0.0], [0.0, 35.0, 30.0], [0.0, -25.0, 70.0], [0.0, 15.0, 110.0]]),
    main_type=MAIN_TYPE_USER_DEFINED,
    subtype=2,
    min_markers=3,
    max_marker_error_mm=0.75,
    part_number=DRILL_PART_NUMBER,
    manufacturer=MANUFACTURER,
    marker_normals=_NORMALS,
)

# Scene tool name → (definition, .rom file name in configs/roms/)
SHIPPED_TOOLS: dict[str, tuple[ToolDefinition, str]] = {
    "Stylus": (STYLUS, "stylus.rom"),
    "Reference": (REFERENCE, "reference.rom"),
    "Tool": (TOOL, "tool.rom"),
    "Drill": (DRILL, "drill.rom"),
}
