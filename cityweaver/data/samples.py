"""One LoD2 building → one training sample: checked, tokenised, or the reason it is skipped.

A building becomes a sample when it passes a minimal check (:func:`check_mesh`: walls and
roof present, enclosed volume 0.25-1.5 × footprint area × height), its triangles fit the
model's context (:func:`face_cap`) and the validator finds no fatal error in it
(:func:`fatal_codes`); closed shells oriented inward are flipped (:func:`prepare`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from cityweaver.data.tokenizer import GROUND, ROOF, WALL, MeshTokenizer, NormBox
from cityweaver.geometry import BuildingMesh, footprint
from cityweaver.geometry.volumes import signed_volume
from cityweaver.io.features import Feature
from cityweaver.quality.validate import validate_feature

VOLUME_RATIO = (0.25, 1.5)  # minimal validity check: volume / (footprint area × height)
WRONG_ORIENTATION = 405  # val3dity: the shell is oriented inward throughout
SHELL_NOT_CLOSED = 302  # val3dity: the errors cityweaver.geometry.repair may mend
# the context of the tiny and small model configs (ModelConfig.max_len): a sample is
# BOS + 9 tokens a triangle + SEP + EOS, so at most (MAX_LEN - 3) // 9 = 227 triangles
MAX_LEN = 2048
SEQUENCE_OVERHEAD = 3


@dataclasses.dataclass
class Prepared:
    tokens: np.ndarray
    prompt_len: int
    box: NormBox
    n_faces: np.ndarray  # (4,) floor, wall, roof, other kept
    dropped: int
    footprint: Any
    reoriented: bool = False
    clipped: bool = False  # a vertex beyond the box margin (roof overhang): clamped


def face_cap(max_faces: int | None, max_len: int = MAX_LEN) -> int:
    """Most triangles a sample may keep: ``max_faces`` where given, never more than the
    model's context ``max_len`` holds."""
    fit = (max_len - SEQUENCE_OVERHEAD) // 9
    return fit if max_faces is None else min(int(max_faces), fit)


def check_mesh(mesh: Any) -> str | None:
    """Why a LoD2 mesh cannot be a training sample, or None (the triangle count is checked
    after tokenising, in :func:`prepare`, on the triangles the tokenizer keeps).

    ``invalid_geometry`` is a minimal check until ``cityweaver.quality`` validates meshes:
    finite coordinates, wall and roof faces present, and an enclosed volume between
    ``VOLUME_RATIO`` × (footprint area × height). Exact edge matching is not used: real
    MultiSurfaces (Rotterdam, 3DBAG) have T-junctions that leave a third of their edges
    unpaired although the shell is closed; the divergence-theorem volume is insensitive to
    T-junctions but collapses for open or inconsistently oriented shells.
    """
    ft = np.asarray(mesh.face_type)
    if not (ft == GROUND).any():
        return "no_footprint"
    if not np.isfinite(mesh.vertices).all() or not (ft == ROOF).any() or not (ft == WALL).any():
        return "invalid_geometry"
    ratio = abs(volume_ratio(mesh))  # an inward-oriented shell is flipped in prepare()
    if not VOLUME_RATIO[0] <= ratio <= VOLUME_RATIO[1]:
        return "invalid_geometry"
    return None


def volume_ratio(mesh: BuildingMesh) -> float:
    """Enclosed volume / (ground-face area × height): ~0.5–1 for real buildings."""
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    t = tris - tris.reshape(-1, 3).mean(axis=0)
    vol = signed_volume(tris)
    ground = t[np.asarray(mesh.face_type) == GROUND]
    d1, d2 = ground[:, 1, :2] - ground[:, 0, :2], ground[:, 2, :2] - ground[:, 0, :2]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum()
    height = float(np.ptp(t[..., 2]))
    return float(vol / max(area * height, 1e-9))


def validation_errors(feature: Feature) -> list[dict[str, Any]]:
    """The errors ``cityweaver.quality.validate`` finds in the building, each with its
    ``code``, ``object`` and ``geometry``."""
    # the validator gets its own vertex array, so nothing it does can change the sample
    copy = dataclasses.replace(feature, vertices=np.array(feature.vertices, copy=True))
    rep = validate_feature(copy)
    return rep.errors if rep is not None else []


def validation_codes(feature: Feature) -> list[int]:
    """Error codes ``cityweaver.quality.validate`` finds in the building."""
    return sorted({int(e["code"]) for e in validation_errors(feature)})


def fatal_codes(codes: list[int], mode: str) -> list[int]:
    """The codes that make a building unusable: ``strict`` all; ``shell`` shell and solid
    errors (3xx-4xx: not closed, non-manifold, wrongly oriented, self-intersecting, ...) and
    not ring or polygon defects (1xx-2xx), which meshing absorbs, nor 601 (two BuildingParts
    overlapping, by millimetres in Vienna's and NRW's data: each part's solid is still
    closed), nor LoD2.0 findings (10xx), which are about quality rather than validity;
    ``minimal`` none."""
    if mode == "strict":
        return codes
    if mode == "shell":
        return [c for c in codes if 300 <= c < 500]
    return []


def prepare(mesh: Any, tok: MeshTokenizer, cap: int | None = None) -> Prepared | str:
    """Tokenise a checked mesh; a skip reason when quantisation leaves no floor or no body,
    or when more than ``cap`` triangles are left after the tokenizer's degenerate and
    duplicate triangles are dropped (:func:`face_cap`; None: the model's context)."""
    reoriented = volume_ratio(mesh) < 0
    if reoriented:  # a closed shell oriented inward (e.g. japanese.city.json): face outward
        mesh = dataclasses.replace(mesh, faces=np.asarray(mesh.faces)[:, [0, 2, 1]])
    enc = tok.encode_mesh(mesh)
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    clipped = bool((np.abs(enc.box.normalise(tris)) > 1.0).any())
    if int(enc.n_groups.sum()) > (face_cap(None) if cap is None else cap):
        return "too_many_faces"
    nf = (enc.prompt_len - 2) // 9
    if nf == 0 or len(enc.ids) - enc.prompt_len - 1 == 0:
        return "invalid_geometry"
    fp = footprint(mesh)
    if fp.is_empty:
        return "no_footprint"
    return Prepared(enc.ids, enc.prompt_len, enc.box, enc.n_groups.astype(np.int32),
                    enc.dropped, fp, reoriented, clipped)
