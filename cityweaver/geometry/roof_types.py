"""Roof types: what a roof is called, from its geometry or from a dataset's own codes.

One definition for the generator (which writes ``cw_roof_type``), the dataset (its labels) and
``evaluate`` (agreement against the ground truth):

- flat vs pitched from geometry: pitched when over ``PITCHED_SHARE`` of the roof area tilts
  more than ``PITCHED_TILT_DEG`` (the issue's rule);
- the kinds the roof model writes (:data:`cityweaver.geometry.roof_primitives.KINDS`), and
  the classes they are compared in: flat, shed, gable, hip, other;
- the AdV ``roofType`` codes of German (NRW) CityGML, mapped onto those classes (9999
  "unknown" maps to nothing).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cityweaver.geometry.mesh import BuildingMesh
from cityweaver.geometry.surfaces import SURFACE_ROOF

PITCHED_TILT_DEG = 5.0
PITCHED_SHARE = 0.3
CLASSES = ("flat", "shed", "gable", "hip", "other")
KIND_CLASS = {"flat": "flat", "shed": "shed", "gable": "gable", "hip": "hip",
              "pyramid": "other", "halfhip": "other"}
ADV_CLASS = {"1000": "flat", "2100": "shed", "2200": "shed", "3100": "gable", "3200": "hip",
             "3300": "other", "3400": "other", "3500": "other", "3600": "other",
             "3700": "other", "3800": "other", "3900": "other", "4000": "other",
             "5000": "other"}


def is_pitched(mesh: BuildingMesh) -> bool:
    """Over ``PITCHED_SHARE`` of the roof area tilts more than ``PITCHED_TILT_DEG``."""
    tris = mesh.vertices[mesh.faces[np.asarray(mesh.face_type) == SURFACE_ROOF]]
    if not len(tris):
        return False
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = np.linalg.norm(n, axis=1)
    tilted = np.abs(n[:, 2]) < np.cos(np.radians(PITCHED_TILT_DEG)) * area
    return bool(area[tilted].sum() > PITCHED_SHARE * area.sum())


def adv_class(code: Any) -> str | None:
    """The class of an AdV ``roofType`` code (None: unknown or not a code)."""
    return ADV_CLASS.get(str(code).strip()) if code is not None else None


__all__ = ["ADV_CLASS", "CLASSES", "KIND_CLASS", "PITCHED_SHARE", "PITCHED_TILT_DEG",
           "adv_class", "is_pitched"]
