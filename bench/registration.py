"""Registration benchmark: the simulated paper protocol on the bundled femur, ours vs SlicerIGT's pipeline.

Writes one Markdown section (``python -m bench registration``). Every scenario runs the same trials through
(1) ``register_surface`` (joint landmark + robust point-to-plane on the exact mesh), (2) SlicerIGT's
vtkLandmarkTransform + vtkIterativeClosestPointTransform (100 iterations, VTK defaults) on the surface points,
as its Fiducials-Model Registration module is used, (3) the same with the landmarks added to the ICP points
(what a user can do by hand) and (4) the perfect-correspondence floor (paired-point fit of the noisy surface
points onto the points truly touched).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from registration_service.algorithms import (
    prepare_model,
    register_surface,
    rigid_fit,
    surface_distances,
    tre_from_covariance,
)

from .registration_sim import PATCH_RADIUS_MM, TRACKER_NOISE_MM, Protocol, load_ct_model
from .registration_slicer import model_polydata, slicerigt_apply, slicerigt_register

FloatArray = NDArray[np.float64]
T = TypeVar("T")
TIMING_REPEATS = 3
TRIALS = int(os.environ.get("NAVREG_BENCH_TRIALS", "400"))
SEED = 20261212
SUCCESS_MM = 2.0
# (name, landmark error mm, surface points, outlier fraction, how landmarks are touched, model error mm RMS)
SCENARIOS = [
    ("LE 1.5 mm, 10 points", 1.5, 10, 0.0, "on-bone", 0.0),
    ("LE 3 mm, 10 points", 3.0, 10, 0.0, "on-bone", 0.0),
    ("LE 1.5 mm, 10 points, 10% outliers", 1.5, 10, 0.1, "on-bone", 0.0),
    ("LE 1.5 mm, 30 points", 1.5, 30, 0.0, "on-bone", 0.0),
    ("LE 1.5 mm, 100 points", 1.5, 100, 0.0, "on-bone", 0.0),
    # Not targets. Landmarks NOT on the bone (isotropic 3D error), to show what the on-bone model costs then;
    # and a model that differs from the bone, which no method can see from 10 points.
    ("LE 1.5 mm, 10 points, landmarks off the bone", 1.5, 10, 0.0, "off-bone", 0.0),
    ("LE 3 mm, 10 points, landmarks off the bone", 3.0, 10, 0.0, "off-bone", 0.0),
    ("LE 1.5 mm, 10 points, model 0.3 mm off the bone", 1.5, 10, 0.0, "on-bone", 0.3),
]


@dataclass
class MethodRecord:
    errors: list[FloatArray] = field(default_factory=list)  # per trial, per target (mm)
    times_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    tables: list[dict[str, float]] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        errors = np.array(self.errors)
        table = (
            {k: float(np.mean([t[k] for t in self.tables])) for k in self.tables[0]} if self.tables else {}
        )
        return {
            "median": float(np.median(errors)),
            "p95": float(np.percentile(errors, 95)),
            "success": float(np.mean(errors.max(axis=1) < SUCCESS_MM)),
            "time_ms": float(np.median(self.times_ms)) if self.times_ms else float("nan"),
            "cpu_ms": float(np.median(self.cpu_ms)) if self.cpu_ms else float("nan"),
            **{f"table_{k}": v for k, v in table.items()},
        }


def _timed(call: Callable[[], T]) -> tuple[T, float, float]:
    """The call's result, its wall and its process CPU time in ms: the fastest of identical runs (shared machine)."""
    best = best_cpu = float("inf")
    for _ in range(TIMING_REPEATS):
        started, started_cpu = time.perf_counter(), time.process_time()
        value = call()
        best = min(best, (time.perf_counter() - started) * 1e3)
        best_cpu = min(best_cpu, (time.process_time() - started_cpu) * 1e3)
    return value, best, best_cpu


def run() -> str:
    vertices, triangles = load_ct_model()
    prep_times = []
    for _ in range(5):
        started = time.perf_counter()
        model = prepare_model(vertices, triangles)
        prep_times.append((time.perf_counter() - started) * 1e3)
    prep_ms = float(np.median(prep_times))
    protocol = Protocol(vertices, triangles)
    polydata = model_polydata(vertices, triangles)
    rng = np.random.default_rng(SEED)

    rows = []
    for name, landmark_error, count, outlier_fraction, landmarks, model_error in SCENARIOS:
        ours, ours_3d, slicer, slicer_landmarks, floor = (MethodRecord() for _ in range(5))
        flagged_bad = bad = flagged = failed = 0
        expected_rms, measured_rms, paper_metric, worst_error = [], [], [], []
        for _ in range(TRIALS):
            trial = protocol.trial(rng, count, landmark_error, outlier_fraction, landmarks, model_error)
            register = partial(
                register_surface,
                model,
                trial.surface_measured,
                trial.landmarks_measured,
                trial.landmarks_planned,
                tracker_noise_mm=TRACKER_NOISE_MM,
                landmark_error_mm=landmark_error,
            )
            result, took, cpu = _timed(register)
            ours.times_ms.append(took)
            ours.cpu_ms.append(cpu)
            errors = protocol.target_errors(result.matrix, trial.true_matrix)
            ours.errors.append(errors)
            ours.tables.append(result.surface_distance_mm)
            is_flagged = result.status == "failed" or bool(result.warnings)
            flagged += is_flagged
            failed += result.status == "failed"
            if errors.max() > SUCCESS_MM:
                bad += 1
                flagged_bad += is_flagged
            expected = tre_from_covariance(result.covariance, model.centroid, protocol.targets)
            expected_rms.append(float(np.sqrt(np.mean(expected**2))))
            measured_rms.append(float(np.sqrt(np.mean(errors**2))))
            paper_metric.append(result.surface_distance_mm["mean"])
            worst_error.append(float(errors.max()))

            as_points_only, took, cpu = _timed(partial(register, landmarks_on_surface=False))
            ours_3d.times_ms.append(took)
            ours_3d.cpu_ms.append(cpu)
            ours_3d.errors.append(protocol.target_errors(as_points_only.matrix, trial.true_matrix))

            (matrix, _), took, cpu = _timed(
                partial(
                    slicerigt_apply,
                    polydata,
                    trial.surface_measured,
                    trial.landmarks_measured,
                    trial.landmarks_planned,
                )
            )
            slicer.times_ms.append(took)
            slicer.cpu_ms.append(cpu)
            slicer.errors.append(protocol.target_errors(matrix, trial.true_matrix))
            mapped = trial.surface_measured @ matrix[:3, :3].T + matrix[:3, 3]
            distances = surface_distances(model, mapped)
            slicer.tables.append(
                {
                    "mean": distances.mean(),
                    "std": distances.std(),
                    "rms": np.sqrt((distances**2).mean()),
                    "max": distances.max(),
                    "min": distances.min(),
                }
            )
            with_landmarks = slicerigt_register(
                polydata,
                np.vstack([trial.surface_measured, trial.landmarks_measured]),
                trial.landmarks_measured,
                trial.landmarks_planned,
            )
            slicer_landmarks.errors.append(protocol.target_errors(with_landmarks, trial.true_matrix))
            ideal = rigid_fit(trial.surface_measured, trial.surface_true)
            floor.errors.append(protocol.target_errors(ideal, trial.true_matrix))
        rows.append(
            {
                "name": name,
                "count": count,
                "targeted": landmarks == "on-bone" and model_error == 0.0,
                "ours": ours.summary(),
                "ours_3d": ours_3d.summary(),
                "slicer": slicer.summary(),
                "slicer_landmarks": slicer_landmarks.summary(),
                "floor": floor.summary(),
                "flag_rate_bad": flagged_bad / bad if bad else 1.0,
                "unflagged_bad": bad - flagged_bad,
                "bad": bad,
                "flagged": flagged / TRIALS,
                "failed": failed / TRIALS,
                "expected_ratio": float(np.mean(expected_rms) / np.mean(measured_rms)),
                "paper_corr": float(np.corrcoef(paper_metric, worst_error)[0, 1]),
            }
        )
    return _markdown(rows, prep_ms, model.face_count)


def _markdown(rows: list[dict], prep_ms: float, faces: int) -> str:
    out = [
        "## Registration accuracy and speed (simulated protocol on the bundled femur)",
        "",
        f"CT model: the bundled femur loop-subdivided twice ({faces} faces). Per trial: a random true pose; 4 planned "
        "landmarks (farthest-point spread over the bone, cap excluded) touched with the stylus on the bone: the tip "
        "misplaced along the bone (Gaussian in the tangent plane, RMS = the landmark error, LE, then onto the "
        f"surface) plus {TRACKER_NOISE_MM} mm RMS tracker noise (the two off-bone scenarios draw LE isotropically in 3D "
        "instead: landmarks not touched on the bone; the very last moves the real bone off the model along the normal "
        "by a smooth field of 0.3 mm RMS, four plane waves of 30-60 mm wavelength); surface points uniform on an "
        f"exposed patch (bone within {PATCH_RADIUS_MM:g} mm of the greater trochanter's lateral point) with "
        f"{TRACKER_NOISE_MM} mm RMS noise; outliers lifted 3-10 mm off the bone along the normal. TRE at 51 held-out "
        f"targets (50 spread over the bone surface + the centre of the bone). {TRIALS} trials per scenario, seed "
        f"{SEED}; every method sees the same trials. Success = every target < {SUCCESS_MM:g} mm in that trial.",
        "",
        "| scenario | method | median TRE | p95 TRE | success | warm ms/registration (wall) | CPU ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for key, label in (
            ("ours", "navreg (joint robust)"),
            ("ours_3d", "navreg, landmarks as 3D points only"),
            ("slicer", "SlicerIGT pipeline"),
            ("slicer_landmarks", "SlicerIGT, landmarks added to the ICP points"),
            ("floor", "perfect correspondences"),
        ):
            s = row[key]
            timing = f"{s['time_ms']:.2f} | {s['cpu_ms']:.2f}" if np.isfinite(s["time_ms"]) else "- | -"
            out.append(
                f"| {row['name']} | {label} | {s['median']:.3f} mm | {s['p95']:.3f} mm | {s['success']:.1%} | {timing} |"
            )
    out += [
        "",
        "The paper's table (mean over trials of each statistic of the exact point-to-surface distance of the "
        "collected points after registration, mm), and how our quality report behaves:",
        "",
        "| scenario | method | mean | STD | RMS | max | min | corr(mean distance, worst TRE) | expected/measured TRE | flagged: TRE > 2 mm trials | flagged: all trials | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for key, label in (("ours", "navreg"), ("slicer", "SlicerIGT")):
            s = row[key]
            extra = (
                f"{row['paper_corr']:+.2f} | {row['expected_ratio']:.2f} | "
                f"{row['flag_rate_bad']:.0%} of {row['bad']} | {row['flagged']:.1%} | {row['failed']:.1%}"
                if key == "ours"
                else "- | - | - | - | -"
            )
            out.append(
                f"| {row['name']} | {label} | {s['table_mean']:.3f} | {s['table_std']:.3f} | {s['table_rms']:.3f} | "
                f"{s['table_max']:.3f} | {s['table_min']:.3f} | {extra} |"
            )
    by_name = {row["name"]: row for row in rows}
    base = by_name["LE 1.5 mm, 10 points"]
    checks = [
        (
            "median TRE ≤ 0.28 mm (LE 1.5 mm, 10 points)",
            base["ours"]["median"] <= 0.28,
            f"{base['ours']['median']:.3f} mm",
        ),
        (
            "median TRE ≤ 0.9x SlicerIGT (LE 1.5 mm, 10 points)",
            base["ours"]["median"] <= 0.9 * base["slicer"]["median"],
            f"{base['ours']['median'] / base['slicer']['median']:.2f}x",
        ),
    ]
    for name in ("LE 1.5 mm, 30 points", "LE 1.5 mm, 100 points"):
        r = by_name[name]
        checks.append(
            (
                f"median TRE no worse than SlicerIGT ({name})",
                r["ours"]["median"] <= r["slicer"]["median"],
                f"{r['ours']['median']:.3f} vs {r['slicer']['median']:.3f} mm",
            )
        )
    for name in ("LE 3 mm, 10 points", "LE 1.5 mm, 10 points, 10% outliers"):
        r = by_name[name]
        checks.append(
            (f"success ≥ 99% ({name})", r["ours"]["success"] >= 0.99, f"{r['ours']['success']:.1%}")
        )
    targeted = [row for row in rows if row["targeted"]]
    checks.append(
        (
            "every trial with a target error > 2 mm failed or warned (every scenario with landmarks on the bone)",
            all(row["flag_rate_bad"] >= 1.0 for row in targeted),
            ", ".join(f"{row['flag_rate_bad']:.0%} of {row['bad']}" for row in targeted),
        )
    )
    speedup = min(row["slicer"]["time_ms"] / row["ours"]["time_ms"] for row in targeted)
    checks.append(
        (
            "warm registration ≥ 10x faster than SlicerIGT (every scenario with landmarks on the bone)",
            speedup >= 10,
            f"≥ {speedup:.1f}x",
        )
    )
    t10 = max(row["ours"]["time_ms"] for row in targeted if row["count"] == 10)
    t100 = by_name["LE 1.5 mm, 100 points"]["ours"]["time_ms"]
    checks.append(
        ("warm registration ≤ 3 ms at 10 points", t10 <= 3.0, f"{t10:.2f} ms (slowest 10-point scenario)")
    )
    checks.append(("warm registration ≤ 10 ms at 100 points", t100 <= 10.0, f"{t100:.2f} ms"))
    checks.append((f"model preparation ≤ 1 s ({faces} faces)", prep_ms <= 1000.0, f"{prep_ms:.0f} ms"))
    ratios = [row["expected_ratio"] for row in targeted]
    checks.append(
        (
            "expected TRE within ±30% of measured (every scenario with landmarks on the bone)",
            all(0.7 <= r <= 1.3 for r in ratios),
            ", ".join(f"{r:.2f}" for r in ratios),
        )
    )
    out += ["", "| target | result | measured |", "|---|---|---|"]
    out += [f"| {label} | {'PASS' if ok else 'MISS'} | {value} |" for label, ok, value in checks]
    for row in rows:
        if not row["targeted"]:
            out.append(
                f"| not a target — {row['name']}: trials with a target error > 2 mm failed or warned, expected TRE | "
                f"- | {row['flag_rate_bad']:.0%} of {row['bad']}: {row['unflagged_bad']} of {TRIALS} trials over 2 mm "
                f"reported ok; expected/measured TRE {row['expected_ratio']:.2f} |"
            )
    out += [
        "",
        f"Model preparation (normals, areas, open3d RaycastingScene BVH): {prep_ms:.0f} ms median of 5. "
        "Registration times are wall clock per call with the model already prepared, the median over trials of "
        f"the fastest of {TIMING_REPEATS} identical runs (the 2-core machine is shared with other work; CPU ms is "
        "the process CPU time of the same runs, less sensitive to that load); "
        "SlicerIGT's are what its Apply buttons run: the landmark transform, ICP (which builds its vtkCellLocator "
        "on every run) and the mean distance the module then reports (a second vtkCellLocator), as ours include our "
        "error table. Speed-up = ratio of the medians in the same scenario.",
    ]
    return "\n".join(out)
