"""Agreement with val3dity's own test suite (../shared/corpus/invalid/val3dity).

For every case whose expected code we implement, we must report that code; every input in
``test_valid/`` must be valid. The agreement table is printed (run with ``-s`` to see it).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from val3dity_io import solids

from cityweaver.io.cityjson import read_cityjson
from cityweaver.quality.checks import IMPLEMENTED, check_geometries, check_geometry

# cases our reader cannot express as val3dity does, with the reason
EXCLUDED = {
    "207_2": "nested rings given as separate .poly facets with hole points; the small .poly "
             "reader of these tests does not model tetgen's hole-point semantics",
}
# cases whose expected code depends on how val3dity is run (metadata says so)
ACCEPT = {"303_cs": {302, 303}}  # "As a Solid error 302, but CompositeSurface 303"


def _metadata(root: Path) -> dict[str, str]:
    text = (root / "test_metadata.yml").read_text()
    out = {}
    for m in re.finditer(r'^\s+"?([\w.\-]+)"?:\s*"?(.*?)"?\s*$', text, re.MULTILINE):
        out[m.group(1)] = m.group(2)
    return out


def _shell_of(root: Path, name: str) -> tuple[np.ndarray, list]:
    for folder in ("test_valid", "test_geometry_generic"):
        p = root / folder / f"{name}.poly"
        if p.exists():
            v, g = solids(p)[0]
            return v, g["boundaries"][0]
    raise FileNotFoundError(name)


def _geometries(root: Path, path: Path, meta: dict[str, str]) -> list[tuple[np.ndarray, dict]]:
    """The solid(s) of one case; cases described as '+ basecube' get basecube (and the other
    named shells) as exterior shells first, as val3dity's test harness does."""
    parts = solids(path)
    extra = re.findall(r"\+\s*([a-z_]\w*)", meta.get(path.stem, "").split("=")[0])
    if not extra or path.suffix != ".poly":
        out = []
        for v, g in parts:
            if len(g["boundaries"][0]) < 4 and path.parent.name == "test_valid":
                g = {"type": "MultiSurface", "lod": "2", "boundaries": g["boundaries"][0]}
            out.append((v, g))
        return out
    order = [n for n in extra if n == "basecube"] + [n for n in extra if n != "basecube"]
    verts, shells = [], []
    for name in order:
        v, shell = _shell_of(root, name)
        off = sum(len(x) for x in verts)
        shells.append([[[i + off for i in r] for r in s] for s in shell])
        verts.append(v)
    v, g = parts[0]
    off = sum(len(x) for x in verts)
    shells.append([[[i + off for i in r] for r in s] for s in g["boundaries"][0]])
    verts.append(v)
    return [(np.concatenate(verts), {"type": "Solid", "lod": "2", "boundaries": shells})]


def _codes(geoms: list[tuple[np.ndarray, dict]]) -> set[int]:
    return {e["code"] for v, g in geoms for e in check_geometry(g, v).errors}


def test_val3dity_suite_agreement(corpus, capsys):
    root = corpus / "invalid" / "val3dity"
    meta = _metadata(root)
    rows, failures = [], []
    for path in sorted((root / "test_geometry_generic").glob("*")):
        if path.suffix not in (".poly", ".off", ".obj"):
            continue
        name = path.stem
        head = name.split("_")[0]
        expected = int(head) if head.isdigit() and "valid" not in name else None
        got = _codes(_geometries(root, path, meta))
        if name in EXCLUDED:
            status = "excluded"
        elif expected is None:
            status = "ok" if not got else "MISMATCH"
        elif expected not in IMPLEMENTED:
            status = "not implemented"
        else:
            ok = bool(got & ACCEPT.get(name, {expected}))
            status = "ok" if ok else "MISMATCH"
        if status == "MISMATCH":
            failures.append(name)
        rows.append((name, expected, sorted(got), status))
    for path in sorted((root / "test_valid").glob("*")):
        if path.suffix in (".poly", ".off", ".obj"):
            got = _codes(_geometries(root, path, meta))
        elif path.suffix == ".json":
            got = set()
            for f in read_cityjson(path):
                for _, g in f.geometries():
                    got |= {e["code"] for e in check_geometry(g, f.vertices).errors}
        else:
            continue
        status = "ok" if not got else "MISMATCH"
        if got and path.stem.startswith("two_objects"):
            status = "known difference"  # see the module docstring of val3dity_io
        elif got:
            failures.append(path.name)
        rows.append((f"valid/{path.name}", None, sorted(got), status))
    with capsys.disabled():
        print("\nval3dity test suite: case, expected, cityweaver, status")
        for r in rows:
            print(f"  {r[0]:32s} {r[1] or 'valid'!s:6s} {r[2]!s:16s} {r[3]}")
        agree = sum(r[3] == "ok" for r in rows)
        judged = sum(r[3] in ("ok", "MISMATCH") for r in rows)
        print(f"  agreement {agree}/{judged} judged cases")
    assert not failures, failures


@pytest.mark.parametrize("name", ["cube_v10.city.json", "cube_v11.city.json",
                                  "torus.city.json", "several_lods_valid.json"])
def test_val3dity_cityjson_valid_cases(corpus, name):
    path = corpus / "invalid" / "val3dity" / "test_cityjson" / name
    codes = set()
    for f in read_cityjson(path):
        for _, g in f.geometries():
            codes |= {e["code"] for e in check_geometry(g, f.vertices).errors}
    assert not codes


def test_batched_checks_equal_one_by_one(corpus):
    """check_geometries over every val3dity case at once (valid and invalid solids, rings with
    every defect, shells sharing points) reports exactly what check_geometry reports for each
    geometry alone: errors, order, values, normals and triangles."""
    root = corpus / "invalid" / "val3dity"
    meta = _metadata(root)
    items = [vg for folder in ("test_geometry_generic", "test_valid")
             for path in sorted((root / folder).glob("*"))
             if path.suffix in (".poly", ".off", ".obj") and path.stem not in EXCLUDED
             for vg in _geometries(root, path, meta)]
    items += [(f.vertices, g) for path in sorted((root / "test_cityjson").glob("*.json"))
              for f in read_cityjson(path) for _, g in f.geometries()]
    assert len(items) > 60
    batched = check_geometries([(g, v) for v, g in items])
    codes = set()
    for (v, g), b in zip(items, batched, strict=True):
        one = check_geometry(g, v)
        assert b.errors == one.errors
        codes |= {e["code"] for e in one.errors}
        if one.normals is not None:
            assert np.array_equal(b.normals, one.normals)
            for k in ("vertices", "faces", "face_poly"):
                assert np.array_equal(b.mesh_parts[k], one.mesh_parts[k])
    assert len(codes) >= 12  # the batch mixes geometries with many different errors
