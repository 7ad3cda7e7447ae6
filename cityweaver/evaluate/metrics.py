"""Per-building metrics of a generated mesh against its ground truth, and their summaries.

For every matched pair: surface distances (:mod:`cityweaver.geometry.distances`: RMSE,
Chamfer, sampled Hausdorff), volumes (:func:`cityweaver.geometry.volumes.building_volume`:
divergence theorem for closed, consistently oriented meshes, 2.5D roof-minus-ground integral
otherwise; ``closed`` says whether every edge has exactly two faces), roof area (faces typed
roof) and roof relief (height span of the roof faces). Rows carry a ``status`` so that the
tables count buildings present on one side only instead of silently dropping them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cityweaver.geometry.distances import SAMPLES, SEED, distance_metrics, triangle_areas
from cityweaver.geometry.surfaces import SURFACE_ROOF
from cityweaver.geometry.volumes import building_volume, faces_closed

STATUS_OK = "ok"
STATUS_MISSING_GENERATED = "missing_generated"  # in the ground truth, not generated
STATUS_MISSING_GROUND_TRUTH = "missing_ground_truth"  # generated, not in the ground truth
STATUS_NO_MESH_GENERATED = "no_mesh_generated"  # generated feature without usable geometry
STATUS_NO_MESH_GROUND_TRUTH = "no_mesh_ground_truth"  # ground truth without LoD2 geometry

STATUS_ERROR = "error"  # the measurement raised; the message is kept in the row
STATUS_DUPLICATE = "duplicate_generated"  # a second generated building with the same id
GENERATED_ONLY = (STATUS_MISSING_GROUND_TRUTH, STATUS_DUPLICATE)  # rows without ground truth

# Per-building numbers summarised in the tables (mean and median over the area's pairs).
METRICS = ("rmse", "chamfer", "hausdorff", "volume_diff", "volume_rel_diff", "roof_area_diff",
           "bmqi_generated", "bmqi_ground_truth", "valid_generated", "valid_ground_truth",
           "closed_generated")


def mesh_triangles(mesh: Any) -> np.ndarray:
    """(m, 3, 3) triangle corner coordinates of a BuildingMesh (or anything with vertices/faces)."""
    return np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces, dtype=np.int64)]


def roof_stats(mesh: Any) -> tuple[float, float]:
    """Roof area (m^2) and roof relief (height span of roof faces, m) of a BuildingMesh."""
    tris = mesh_triangles(mesh)
    roof = np.asarray(mesh.face_type) == SURFACE_ROOF
    if not roof.any():
        return 0.0, 0.0
    rt = tris[roof]
    z = rt[:, :, 2]
    return float(triangle_areas(rt).sum()), float(z.max() - z.min())


def compare_meshes(generated: Any, ground_truth: Any, samples: int = SAMPLES,
                   seed: int = SEED) -> dict[str, float | bool]:
    """Every geometric metric of one generated / ground-truth mesh pair (no BMQI)."""
    tg, tt = mesh_triangles(generated), mesh_triangles(ground_truth)
    row: dict[str, float | bool] = dict(distance_metrics(tg, tt, samples, seed))
    vg = building_volume(generated.vertices, generated.faces, generated.face_type)
    vt = building_volume(ground_truth.vertices, ground_truth.faces, ground_truth.face_type)
    rag, _ = roof_stats(generated)
    rat, relief = roof_stats(ground_truth)
    row.update({
        "volume_generated": vg, "volume_ground_truth": vt, "volume_diff": vg - vt,
        "volume_rel_diff": (vg - vt) / vt if vt > 0 else math.nan,
        "roof_area_generated": rag, "roof_area_ground_truth": rat, "roof_area_diff": rag - rat,
        "roof_relief_ground_truth": relief,
        "height_ground_truth": float(np.ptp(tt[:, :, 2])),
        "closed_generated": faces_closed(np.asarray(generated.faces)),
        "closed_ground_truth": faces_closed(np.asarray(ground_truth.faces)),
    })
    return row


def _stat(values: list[float]) -> dict[str, float | None]:
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(arr) == 0:
        return {"mean": None, "median": None}
    return {"mean": float(arr.mean()), "median": float(np.median(arr))}


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Counts by status and mean / median of each metric over the evaluated pairs.

    Booleans (validity, closedness) are summarised as shares; metrics absent from every row
    (e.g. BMQI without the quality module) are left out rather than reported as zero.
    """
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    pairs = [r for r in rows if r["status"] == STATUS_OK]
    out: dict[str, Any] = {
        "ground_truth": sum(v for k, v in counts.items() if k not in GENERATED_ONLY),
        "ground_truth_lod2": sum(v for k, v in counts.items()
                                 if k not in GENERATED_ONLY + (STATUS_NO_MESH_GROUND_TRUTH,)),
        "pairs": len(pairs),
        "status": dict(sorted(counts.items())),
    }
    for m in METRICS:
        vals = [float(r[m]) for r in pairs if m in r and r[m] is not None]
        if vals:
            out[m] = _stat(vals)
    return out
