"""Readers for val3dity's own test formats (.poly, .off, .obj) into CityJSON-like geometries.

Only what the val3dity test suite needs: each file becomes one or more Solids (one shell; .obj
``o`` lines start a new object), as val3dity validates them by default.

Known difference: ``test_valid/two_objects_1.obj`` / ``two_objects_2.obj`` are listed as valid,
but the second cube's top face is ``f 5 6 7 7`` (a repeated vertex): we report 102
CONSECUTIVE_POINTS_SAME there, val3dity's OBJ reader evidently drops the repeat.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def read_poly(path: Path) -> tuple[np.ndarray, list[list[list[int]]]]:
    """Tetgen .poly: vertices, then facets of (rings, hole points). Returns (vertices, shell)."""
    tok = [ln.split("#")[0].split() for ln in path.read_text().splitlines()]
    lines = iter([t for t in tok if t])
    nv = int(next(lines)[0])
    verts = {}
    for _ in range(nv):
        t = next(lines)
        verts[int(t[0])] = [float(x) for x in t[1:4]]
    ids = sorted(verts)
    index = {k: i for i, k in enumerate(ids)}
    v = np.asarray([verts[k] for k in ids], dtype=float)
    nf = int(next(lines)[0])
    shell = []
    for _ in range(nf):
        head = next(lines)
        nrings, nholes = int(head[0]), int(head[1]) if len(head) > 1 else 0
        rings = []
        for _ in range(nrings):
            t = next(lines)
            k = int(t[0])
            rings.append([index[int(x)] for x in t[1:1 + k]])
        for _ in range(nholes):
            next(lines)
        shell.append(rings)
    return v, shell


def read_off(path: Path) -> tuple[np.ndarray, list[list[list[int]]]]:
    tok = [ln.split("#")[0].split() for ln in path.read_text().splitlines()]
    tok = [t for t in tok if t]
    if tok[0][0].upper() == "OFF":
        tok = tok[1:] if len(tok[0]) == 1 else [tok[0][1:]] + tok[1:]
    nv, nf = int(tok[0][0]), int(tok[0][1])
    v = np.asarray([[float(x) for x in t[:3]] for t in tok[1:1 + nv]])
    shell = []
    for t in tok[1 + nv:1 + nv + nf]:
        k = int(t[0])
        shell.append([[int(x) for x in t[1:1 + k]]])
    return v, shell


def read_obj(path: Path) -> list[tuple[np.ndarray, list[list[list[int]]]]]:
    verts: list[list[float]] = []
    objects: list[list[list[list[int]]]] = [[]]
    for ln in path.read_text().splitlines():
        t = ln.split()
        if not t:
            continue
        if t[0] == "v":
            verts.append([float(x) for x in t[1:4]])
        elif t[0] == "o" and objects[-1]:
            objects.append([])
        elif t[0] == "f":
            objects[-1].append([[int(x.split("/")[0]) - 1 for x in t[1:]]])
    v = np.asarray(verts)
    return [(v, shell) for shell in objects if shell]


def solids(path: Path) -> list[tuple[np.ndarray, dict[str, Any]]]:
    """(vertices, geometry) per object in a .poly/.off/.obj file, as CityJSON Solids."""
    if path.suffix == ".poly":
        parts = [read_poly(path)]
    elif path.suffix == ".off":
        parts = [read_off(path)]
    else:
        parts = read_obj(path)
    out = []
    for v, shell in parts:
        out.append((v, {"type": "Solid", "lod": "2", "boundaries": [shell]}))
    return out
