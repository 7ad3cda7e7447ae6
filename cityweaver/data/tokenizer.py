"""Building meshes ↔ token sequences (paper §3.2.1; ``docs/ARCHITECTURE.md`` "Tokens").

A building is a list of triangles in metres. Each coordinate is normalised per axis into
[-0.95, 0.95] by a per-building :class:`NormBox` (footprint bounding box in x/y, ground..top in
z; ground maps to -0.95), quantised to ``bins`` levels over [-1, 1] (the 0.05 margin leaves room
for roof overhangs beyond the footprint) and written as one token per coordinate.

Vocabulary: ``PAD=0, BOS=1, EOS=2, SEP=3``; coordinate tokens from 4. In ``axis`` mode x, y and z
have separate ranges (``4 + axis * bins + q``, axis 0 = x, 1 = y, 2 = z); in ``unified`` mode
(MeshXL, for the ablation) all axes share ``4 + q``. Each vertex is written x, y, z.

Sequence: ``BOS, floor triangles (9 tokens each), SEP, wall, roof then other triangles, EOS``.
``prompt_len`` is the index of the first token after SEP: tokens before it condition the model
but carry no loss. The order is canonical, so a mesh always gives the same sequence whatever
order its faces came in: each triangle is rotated (keeping its orientation) to start at its
lowest quantised (z, y, x) vertex, and triangles are sorted within their group by their
quantised vertices. Floor triangles are oriented facing down, as a solid's ground surface is,
so a footprint triangulated at generation time gives the same kind of prompt as training.
Triangles that quantisation makes degenerate (a repeated vertex or zero area) or duplicate are
dropped and counted.

Aspect ratio: x and y are normalised *independently* (each fills the full range), following the
paper's per-axis normalisation: every axis gets the full ``bins`` resolution, and the box
(stored with every sample) restores metres exactly. A long thin building is therefore
stretched in token space; the model sees its true shape only through the image and the box.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import mapbox_earcut
import numpy as np

from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_OTHER, SURFACE_ROOF, SURFACE_WALL

PAD, BOS, EOS, SEP = 0, 1, 2, 3
N_SPECIAL = 4
# face groups: the surface codes of cityweaver.geometry.surfaces
GROUND, WALL, ROOF, OTHER = SURFACE_GROUND, SURFACE_WALL, SURFACE_ROOF, SURFACE_OTHER
# which part of a decoded sequence a triangle came from
PART_FLOOR, PART_GENERATED = 0, 1

NORM_LO, NORM_HI = -0.95, 0.95
MIN_EXTENT_M = 0.01  # a box side is never thinner than this (a flat or degenerate footprint)


@dataclass(frozen=True)
class NormBox:
    """Per-building normalisation box, metres: x/y from the footprint bbox, z ground..top.

    Stored as 6 floats ``(xmin, ymin, zmin, xmax, ymax, zmax)``; ``zmin`` is the ground.
    """

    xmin: float
    ymin: float
    zmin: float
    xmax: float
    ymax: float
    zmax: float

    @classmethod
    def from_array(cls, a: Any) -> NormBox:
        v = [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]
        if len(v) != 6:
            raise ValueError(f"a NormBox has 6 values, got {len(v)}")
        return cls(*v)

    def to_array(self) -> np.ndarray:
        return np.array([self.xmin, self.ymin, self.zmin, self.xmax, self.ymax, self.zmax])

    @classmethod
    def from_footprint(cls, xy: np.ndarray, ground_z: float, height: float) -> NormBox:
        """Box of footprint points ``xy`` (n, 2) and a building ``height`` above ``ground_z``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        lo, hi = _widen(lo, hi)
        z0 = float(ground_z)
        z1 = z0 + max(float(height), MIN_EXTENT_M)
        return cls(float(lo[0]), float(lo[1]), z0, float(hi[0]), float(hi[1]), z1)

    @property
    def lo(self) -> np.ndarray:
        return np.array([self.xmin, self.ymin, self.zmin])

    @property
    def hi(self) -> np.ndarray:
        return np.array([self.xmax, self.ymax, self.zmax])

    @property
    def center_xy(self) -> tuple[float, float]:
        return (self.xmin + self.xmax) / 2, (self.ymin + self.ymax) / 2

    def normalise(self, pts: np.ndarray) -> np.ndarray:
        """Metres → [-0.95, 0.95] per axis (values outside the box fall beyond, up to ±1)."""
        lo, hi = self.lo, self.hi
        return NORM_LO + (np.asarray(pts, dtype=np.float64) - lo) / (hi - lo) * (NORM_HI - NORM_LO)

    def denormalise(self, u: np.ndarray) -> np.ndarray:
        lo, hi = self.lo, self.hi
        return lo + (np.asarray(u, dtype=np.float64) - NORM_LO) / (NORM_HI - NORM_LO) * (hi - lo)


def _widen(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grow sides thinner than MIN_EXTENT_M symmetrically, so normalising never divides by 0."""
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, MIN_EXTENT_M / 2)
    thin = hi - lo < MIN_EXTENT_M
    return np.where(thin, mid - half, lo), np.where(thin, mid + half, hi)


class Encoded(NamedTuple):
    ids: np.ndarray  # int64
    prompt_len: int
    box: NormBox
    dropped: int  # degenerate or duplicate triangles left out
    n_groups: np.ndarray  # (4,) triangles kept per group: floor, wall, roof, other


class Decoded(NamedTuple):
    triangles: np.ndarray  # (k, 3, 3) float64, metres
    part: np.ndarray  # (k,) int8: PART_FLOOR or PART_GENERATED


class MeshTokenizer:
    """Triangles in metres ↔ token ids; see the module docstring for the exact format."""

    def __init__(self, bins: int = 128, mode: str = "axis"):
        if mode not in ("axis", "unified"):
            raise ValueError(f"tokenizer mode must be 'axis' or 'unified', not {mode!r}")
        if bins < 2:
            raise ValueError("bins must be at least 2")
        self.bins = int(bins)
        self.mode = mode

    # ----- vocabulary -------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return N_SPECIAL + (3 if self.mode == "axis" else 1) * self.bins

    def axis_range(self, axis: int) -> tuple[int, int]:
        """Token ids ``[start, stop)`` a coordinate of ``axis`` (0 x, 1 y, 2 z) may take."""
        start = N_SPECIAL + (axis * self.bins if self.mode == "axis" else 0)
        return start, start + self.bins

    def config(self) -> dict[str, Any]:
        return {"bins": self.bins, "mode": self.mode, "vocab_size": self.vocab_size,
                "pad": PAD, "bos": BOS, "eos": EOS, "sep": SEP,
                "norm_range": [NORM_LO, NORM_HI], "vertex_order": "xyz",
                "groups": "floor, SEP, wall, roof, other"}

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> MeshTokenizer:
        return cls(bins=int(cfg.get("bins", 128)), mode=str(cfg.get("mode", "axis")))

    def bin_size(self, box: NormBox) -> np.ndarray:
        """One quantisation step per axis in metres, in ``box``: the only place the step is
        derived (snapping tolerances of generation are multiples of it)."""
        return 2.0 / (self.bins - 1) * (box.hi - box.lo) / (NORM_HI - NORM_LO)

    def half_bin(self, box: NormBox) -> np.ndarray:
        """Half a quantisation step per axis in metres: the round-trip error bound."""
        return self.bin_size(box) / 2

    # ----- quantisation ------------------------------------------------------------------
    def quantise(self, u: np.ndarray) -> np.ndarray:
        q = np.rint((np.asarray(u) + 1.0) / 2.0 * (self.bins - 1))
        return np.clip(q, 0, self.bins - 1).astype(np.int64)

    def dequantise(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, dtype=np.float64) / (self.bins - 1) * 2.0 - 1.0

    # ----- encoding ----------------------------------------------------------------------
    def canonical(self, q: np.ndarray, group: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Canonical order of quantised triangles ``q`` (k, 3, 3) with ``group`` (k,).

        Returns the kept triangles, their groups and how many were dropped (degenerate or
        duplicate).
        """
        q = np.asarray(q, dtype=np.int64).reshape(-1, 3, 3)
        group = np.asarray(group, dtype=np.int64).reshape(-1)
        keep = ~_degenerate(q)
        q, group = q[keep], group[keep]
        dropped = int((~keep).sum())
        q = _rotate_to_lowest(q, self.bins)
        # lexsort: last key is primary. Sort by group, then v0 (z, y, x), v1, v2.
        keys = [q[:, v, a] for v in (2, 1, 0) for a in (0, 1, 2)] + [group]
        order = np.lexsort(keys)
        q, group = q[order], group[order]
        if len(q) > 1:
            flat = np.concatenate([q.reshape(len(q), 9), group[:, None]], axis=1)
            dup = np.zeros(len(q), dtype=bool)
            dup[1:] = (flat[1:] == flat[:-1]).all(axis=1)
            q, group = q[~dup], group[~dup]
            dropped += int(dup.sum())
        return q, group, dropped

    def _tokens(self, q: np.ndarray) -> np.ndarray:
        """Coordinate ids of quantised triangles (k, 3, 3), flattened x, y, z per vertex."""
        offs = np.arange(3) * self.bins if self.mode == "axis" else np.zeros(3, np.int64)
        return (N_SPECIAL + q + offs).reshape(-1).astype(np.int64)

    def encode_triangles(self, triangles: np.ndarray, face_type: np.ndarray,
                         box: NormBox | None = None) -> Encoded:
        """Encode triangles (k, 3, 3) in metres with their face types (GROUND/WALL/ROOF/OTHER).

        Without ``box``, it is taken from the ground triangles' bounding box (all triangles'
        where there is no ground) and the vertical range of all triangles.
        """
        tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
        ftype = np.asarray(face_type, dtype=np.int64).reshape(-1)
        if len(ftype) != len(tris):
            raise ValueError("one face type per triangle is needed")
        if box is None:
            box = box_of_triangles(tris, ftype)
        floor = ftype == GROUND
        tris = np.where(floor[:, None, None] & (_signed_area_xy(tris) > 0)[:, None, None],
                        tris[:, [0, 2, 1]], tris)  # floors face down
        q = self.quantise(box.normalise(tris))
        group = np.where(floor, 0, np.where(ftype == WALL, 1, np.where(ftype == ROOF, 2, 3)))
        q, group, dropped = self.canonical(q, group)
        n_groups = np.bincount(group, minlength=4)[:4]
        nf = int(n_groups[0])
        ids = np.concatenate([[BOS], self._tokens(q[:nf]), [SEP], self._tokens(q[nf:]), [EOS]])
        return Encoded(ids.astype(np.int64), 1 + 9 * nf + 1, box, dropped, n_groups)

    def encode(self, mesh: Any) -> tuple[np.ndarray, int, NormBox]:
        """Encode a ``cityweaver.geometry.BuildingMesh``: ground faces are the prompt."""
        enc = self.encode_mesh(mesh)
        return enc.ids, enc.prompt_len, enc.box

    def encode_mesh(self, mesh: Any) -> Encoded:
        """Like :meth:`encode`, also telling how many triangles were dropped."""
        tris = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
        return self.encode_triangles(tris, mesh.face_type)

    def encode_prompt(self, footprint: Any, ground_z: float,
                      height: float) -> tuple[np.ndarray, NormBox]:
        """The prompt for generation: ``BOS, floor triangles, SEP`` and the box to decode with.

        ``footprint`` is triangles (k, 3, 2) in metres or a shapely (Multi)Polygon, which is
        triangulated here. The box comes from the footprint bbox and ``height``.
        """
        tri_xy = footprint_triangles(footprint)
        box = NormBox.from_footprint(tri_xy.reshape(-1, 2), ground_z, height)
        tris = np.concatenate([tri_xy, np.full(tri_xy.shape[:2] + (1,), float(ground_z))], axis=2)
        enc = self.encode_triangles(tris, np.full(len(tris), GROUND), box)
        return enc.ids[: enc.prompt_len], box

    # ----- decoding ----------------------------------------------------------------------
    def decode(self, ids: Any, box: NormBox | Sequence[float] | np.ndarray) -> Decoded:
        """Token ids → ``Decoded(triangles (k, 3, 3) metres, part (k,))``.

        Accepts a full training sequence or a generated one (possibly with padding, without
        EOS, or cut mid-triangle): BOS/PAD are skipped, decoding stops at EOS, an incomplete
        last triangle and triangles with a coordinate token of the wrong axis are left out.
        """
        if not isinstance(box, NormBox):
            box = NormBox.from_array(box)
        a = _as_int_array(ids)
        eos = np.flatnonzero(a == EOS)
        if len(eos):
            a = a[: eos[0]]
        sep = np.flatnonzero(a == SEP)
        parts = [a] if not len(sep) else [a[: sep[0]], a[sep[0] + 1:]]
        tris, labels = [], []
        for label, seg in zip((PART_FLOOR, PART_GENERATED), parts, strict=False):
            q = self._coords(seg)
            tris.append(box.denormalise(self.dequantise(q)))
            labels.append(np.full(len(q), label, dtype=np.int8))
        return Decoded(np.concatenate(tris).reshape(-1, 3, 3), np.concatenate(labels))

    def _coords(self, seg: np.ndarray) -> np.ndarray:
        """Quantised triangles (k, 3, 3) from a run of ids; malformed triangles are dropped."""
        seg = seg[seg >= N_SPECIAL]
        k = len(seg) // 9
        t = seg[: 9 * k].reshape(k, 3, 3) - N_SPECIAL
        if self.mode == "axis":
            t = t - np.arange(3) * self.bins
        ok = ((t >= 0) & (t < self.bins)).all(axis=(1, 2))
        return t[ok]


def _as_int_array(ids: Any) -> np.ndarray:
    if hasattr(ids, "detach"):  # a torch tensor, without importing torch here
        ids = ids.detach().cpu().numpy()
    return np.asarray(ids, dtype=np.int64).reshape(-1)


def _degenerate(q: np.ndarray) -> np.ndarray:
    """Triangles with a repeated vertex or zero area (collinear), on integer coordinates."""
    e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    return np.asarray(~np.cross(e1, e2).any(axis=1))


def _rotate_to_lowest(q: np.ndarray, bins: int) -> np.ndarray:
    """Rotate each triangle's vertices cyclically to start at its lowest (z, y, x) vertex."""
    key = (q[:, :, 2] * bins + q[:, :, 1]) * bins + q[:, :, 0]
    start = key.argmin(axis=1)
    order = (start[:, None] + np.arange(3)) % 3
    return np.take_along_axis(q, order[:, :, None], axis=1)


def _signed_area_xy(tris: np.ndarray) -> np.ndarray:
    a, b, c = tris[:, 0, :2], tris[:, 1, :2], tris[:, 2, :2]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                  - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def box_of_triangles(tris: np.ndarray, face_type: np.ndarray) -> NormBox:
    """NormBox of a mesh: bbox of its ground triangles in x/y (all if none), z from all."""
    tris = np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)
    ground = tris[np.asarray(face_type) == GROUND]
    src = ground if len(ground) else tris
    z = tris[..., 2]
    zg = float(ground[..., 2].min()) if len(ground) else float(z.min())
    return NormBox.from_footprint(src[..., :2].reshape(-1, 2), zg, float(z.max()) - zg)


def footprint_triangles(footprint: Any) -> np.ndarray:
    """Triangles (k, 3, 2) of a footprint: given as such, or earcut of a shapely polygon."""
    if hasattr(footprint, "geom_type"):
        polys = list(getattr(footprint, "geoms", [footprint]))
        out = [_earcut(p) for p in polys if p.geom_type == "Polygon" and not p.is_empty]
        return np.concatenate(out) if out else np.zeros((0, 3, 2))
    return np.asarray(footprint, dtype=np.float64).reshape(-1, 3, 2)


def _earcut(poly: Any) -> np.ndarray:
    rings = [np.asarray(poly.exterior.coords)[:-1, :2]]
    rings += [np.asarray(r.coords)[:-1, :2] for r in poly.interiors]
    verts = np.concatenate(rings)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    idx = np.asarray(mapbox_earcut.triangulate_float64(verts, ends), dtype=np.int64)
    return verts[idx.reshape(-1, 3)]


__all__ = [
    "BOS",
    "EOS",
    "GROUND",
    "N_SPECIAL",
    "OTHER",
    "PAD",
    "PART_FLOOR",
    "PART_GENERATED",
    "ROOF",
    "SEP",
    "WALL",
    "Decoded",
    "Encoded",
    "MeshTokenizer",
    "NormBox",
    "box_of_triangles",
    "footprint_triangles",
]
