"""Where the simulated surgeon touches the bone: landmarks, surface points, held-out targets (pure numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vicra_sim.model import closest_points_on_triangles

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Surface:
    """A triangle mesh (RAS, mm) with its per-vertex normals and the vertices a surgeon can reach."""

    vertices: FloatArray
    triangles: IntArray
    vertex_normals: FloatArray
    exposed: NDArray[np.bool_]  # vertices on bone (not on the flat cut cap)


def _face_geometry(vertices: FloatArray, triangles: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(double_area, 1e-12)[:, None]
    return normals, double_area / 2.0, (a + b + c) / 3.0


def cut_cap_faces(
    vertices: FloatArray, triangles: IntArray, *, min_area_fraction: float = 0.01, tolerance_mm: float = 0.5
) -> NDArray[np.bool_]:
    """Faces of the largest flat patch (where a scanned bone was cut), if it is at least min_area_fraction
    of the whole surface; such a cap is an artefact of the model, not bone anyone could touch."""
    normals, areas, centres = _face_geometry(vertices, triangles)
    offsets = np.einsum("ij,ij->i", normals, centres)
    best = np.zeros(len(triangles), dtype=bool)
    best_area = 0.0
    order = np.argsort(-areas)
    tried = np.zeros(len(triangles), dtype=bool)
    for i in order:
        if tried[i]:
            continue
        same = (normals @ normals[i] > 0.995) & (np.abs(offsets - offsets[i]) < tolerance_mm)
        tried |= same
        area = float(areas[same].sum())
        if area > best_area:
            best, best_area = same, area
    if best_area < min_area_fraction * float(areas.sum()):
        return np.zeros(len(triangles), dtype=bool)
    return best


def prepare_surface(vertices: FloatArray, triangles: IntArray) -> Surface:
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    normals, areas, _ = _face_geometry(vertices, triangles)
    vertex_normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vertex_normals, triangles[:, k], normals * areas[:, None])
    vertex_normals /= np.maximum(np.linalg.norm(vertex_normals, axis=1), 1e-12)[:, None]
    cap = cut_cap_faces(vertices, triangles)
    exposed = np.zeros(len(vertices), dtype=bool)
    exposed[np.unique(triangles[~cap])] = True
    if cap.any():
        # keep clear of the cut edge by a few mm
        cap_points = vertices[np.unique(triangles[cap])]
        centre = cap_points.mean(axis=0)
        cap_normal = normals[cap][0]
        height = (vertices - centre) @ cap_normal
        exposed &= height < -3.0
    return Surface(vertices, triangles, vertex_normals, exposed)


def farthest_points(points: FloatArray, count: int, rng: np.random.Generator) -> IntArray:
    """Indices of a well-spread subset: greedy farthest-point sampling from a random start."""
    if count > len(points):
        raise ValueError(f"asked for {count} points from {len(points)}")
    chosen = [int(rng.integers(len(points)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(distance))
        chosen.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def choose_landmarks(surface: Surface, count: int, rng: np.random.Generator) -> FloatArray:
    """Well-spread planned landmarks on the exposed bone (model vertices, RAS)."""
    candidates = np.flatnonzero(surface.exposed)
    picked = candidates[farthest_points(surface.vertices[candidates], count, rng)]
    return surface.vertices[picked].copy()


def choose_surface_points(
    surface: Surface, count: int, rng: np.random.Generator, *, avoid: FloatArray | None = None
) -> FloatArray:
    """Well-spread surface points on the exposed bone, away from the given points (e.g. the landmarks)."""
    candidates = np.flatnonzero(surface.exposed)
    points = surface.vertices[candidates]
    if avoid is not None and len(avoid):
        nearest = np.min(np.linalg.norm(points[:, None, :] - avoid[None, :, :], axis=2), axis=1)
        keep = nearest > 5.0
        if keep.sum() >= count:
            candidates, points = candidates[keep], points[keep]
    return points[farthest_points(points, count, rng)].copy()


def nearest_vertex(surface: Surface, point: FloatArray) -> int:
    return int(np.argmin(np.linalg.norm(surface.vertices - point, axis=1)))


def closest_point_on_surface(surface: Surface, point: FloatArray) -> FloatArray:
    """The exact closest point of the triangle mesh to ``point``."""
    p = np.asarray(point, dtype=np.float64)
    candidates = closest_points_on_triangles(p, surface.vertices[surface.triangles])
    return np.asarray(candidates[int(np.argmin(np.linalg.norm(candidates - p, axis=1)))], dtype=np.float64)


def touched_point(
    surface: Surface, planned: FloatArray, error_rms_mm: float, rng: np.random.Generator
) -> FloatArray:
    """Where a surgeon aiming at ``planned`` actually touches: an offset in the surface's tangent plane with
    the given RMS (3D), brought back onto the bone at the closest surface point."""
    normal = surface.vertex_normals[nearest_vertex(surface, planned)]
    offset = rng.normal(0.0, error_rms_mm / np.sqrt(2.0), size=3)
    offset -= normal * (offset @ normal)
    return closest_point_on_surface(surface, planned + offset)


def held_out_targets(surface: Surface, used: FloatArray, *, min_distance_mm: float = 2.0) -> FloatArray:
    """Exposed model vertices not within min_distance_mm of any point used for registration."""
    points = surface.vertices[surface.exposed]
    if len(used) == 0:
        return points.copy()
    nearest = np.min(np.linalg.norm(points[:, None, :] - used[None, :, :], axis=2), axis=1)
    return points[nearest >= min_distance_mm].copy()


def target_errors(estimated: FloatArray, true: FloatArray, targets_ras: FloatArray) -> FloatArray:
    """Per-target registration error (mm): a model point p sits at true⁻¹·p in the reference frame; the
    estimate maps that back to estimated·true⁻¹·p, and the error is its distance from p."""
    moved = np.asarray(estimated) @ np.linalg.inv(np.asarray(true))
    homogeneous = np.c_[targets_ras, np.ones(len(targets_ras))]
    mapped = (homogeneous @ moved.T)[:, :3]
    return np.asarray(np.linalg.norm(mapped - targets_ras, axis=1), dtype=np.float64)


def error_summary(errors: FloatArray) -> dict[str, float]:
    errors = np.asarray(errors, dtype=np.float64)
    return {
        "mean": float(errors.mean()),
        "rms": float(np.sqrt(np.mean(errors**2))),
        "max": float(errors.max()),
    }
