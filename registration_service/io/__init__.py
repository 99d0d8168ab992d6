"""File formats the registration service reads and writes: models, point lists, ITK transforms.

Everything returned is in Slicer's scene space (RAS, mm); files that declare LPS are converted on read.
"""

from registration_service.io.mesh import MeshFormatError, TriangleMesh, load_mesh, ply_text, write_ply
from registration_service.io.points import PointFormatError, PointSet, load_points, write_markups_json
from registration_service.io.transforms import TransformFormatError, read_itk_transform, write_itk_transform

__all__ = [
    "MeshFormatError",
    "PointFormatError",
    "PointSet",
    "TransformFormatError",
    "TriangleMesh",
    "load_mesh",
    "load_points",
    "ply_text",
    "read_itk_transform",
    "write_itk_transform",
    "write_markups_json",
    "write_ply",
]
