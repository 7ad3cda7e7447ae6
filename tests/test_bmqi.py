"""BMQI: definition on synthetic meshes, calibration on real ground truth and broken copies."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cityweaver.geometry import footprint, mesh_from_geometry
from cityweaver.quality import bmqi
from cityweaver.quality.breakage import BREAKAGES, box_out, tilt_wall
from cityweaver.quality.calibration import Calibration, iter_meshes


def _gabled(w=10.0, d=8.0, h=6.0, ridge=3.0):
    """A closed gabled house Solid with semantics (ground, 4 walls, 2 roof planes)."""
    v = np.array([[0, 0, 0], [w, 0, 0], [w, d, 0], [0, d, 0],
                  [0, 0, h], [w, 0, h], [w, d, h], [0, d, h],
                  [0, d / 2, h + ridge], [w, d / 2, h + ridge]], dtype=float)
    shell = [[[0, 3, 2, 1]], [[0, 1, 5, 4]], [[1, 2, 6, 9, 5]], [[2, 3, 7, 6]],
             [[3, 0, 4, 8, 7]], [[4, 5, 9, 8]], [[6, 7, 8, 9]]]
    sem = {"surfaces": [{"type": "GroundSurface"}, {"type": "WallSurface"},
                        {"type": "RoofSurface"}], "values": [[0, 1, 1, 1, 1, 2, 2]]}
    return v, {"type": "Solid", "lod": "2", "boundaries": [shell], "semantics": sem}


def test_gabled_house_scores_high_and_components_are_exact():
    v, g = _gabled()
    m = mesh_from_geometry(g, v)
    r = bmqi.score(m)
    assert r.s_adj == 1.0 and r.s_smo == 1.0 and r.r_fv == 1.0 and r.r_oe == 1.0
    assert 0.6 < r.s_geom < 1.0
    assert r.r_aa == pytest.approx((r.s_adj * r.s_smo * r.s_geom) ** (1 / 3))
    assert r.bmqi == pytest.approx((r.r_aa * r.r_fv * r.r_oe) ** (1 / 3))
    assert r.bmqi > 0.95


def test_each_defect_lowers_its_own_factor():
    v, g = _gabled()
    m = mesh_from_geometry(g, v)
    fp = footprint(m)
    base = bmqi.score(m, fp)
    tilted = bmqi.score(tilt_wall(m, 5.0), fp)
    assert tilted.r_fv < 1.0 and tilted.r_oe < 1.0   # leaning out also leaves the footprint
    assert bmqi.score(box_out(m, 2.0, fp), fp).r_oe == pytest.approx((1 + 0.01) / (2 + 0.01))
    assert bmqi.score(BREAKAGES["delete_roof_face"](m, fp), fp).s_adj < 1.0
    assert bmqi.score(BREAKAGES["collapse_roof"](m, fp), fp).s_smo == 0.0
    assert bmqi.score(BREAKAGES["vertex_noise_0.5m"](m, fp), fp).r_fv < 0.5
    for name, brk in BREAKAGES.items():
        assert bmqi.score(brk(m, fp), fp).bmqi < base.bmqi, name


def test_t_junction_is_not_a_hole():
    """A wall split in two at a vertex on the roof's edge: still watertight for S_adj."""
    v, g = _gabled()
    v = np.vstack([v, [[5.0, 0, 0], [5.0, 0, 6.0]]])  # 10, 11: points on the front wall's edges
    shell = g["boundaries"][0]
    shell[1] = [[0, 10, 11, 4]]
    shell.insert(2, [[10, 1, 5, 11]])
    g["semantics"]["values"] = [[0, 1, 1, 1, 1, 1, 2, 2]]
    m = mesh_from_geometry(g, v)
    assert (m.edge_face_count == 1).sum() > 0  # raw triangle edges do not match
    assert bmqi.score(m).s_adj == 1.0


def test_definition_is_json_and_complete():
    d = bmqi.definition()
    json.dumps(d)
    for key in ("alpha", "beta", "epsilon", "normal_bins", "fv_tol_deg", "oe_tol_m",
                "classification", "combination"):
        assert key in d


def test_calibration_on_real_ground_truth(corpus):
    """A sample of real LoD2 buildings (PLATEAU CityGML, 3DBAG, Rotterdam, Vienna): median BMQI
    ≥ 0.95, and ≥ 99 % of (original, broken copy) pairs ranked right. The whole corpus:
    bench/bmqi_calibration.py."""
    plateau = ["27100_osaka-shi/52350301_bldg_6697_op.gml", "17206_kaga-shi/54363371_bldg_6697.gml",
               "13111_ota-ku/53392633_bldg_6697_2_op.gml",
               "14201_yokosuka-shi/52397519_bldg_6697_op.gml"]
    cj = corpus / "cityjson"
    samples = {"plateau": ([corpus / "plateau" / p for p in plateau], 12),
               "3dbag": ([cj / "3dbag/5870_ext.jsonl", cj / "3dbag/tile_901_trimmed.jsonl"], 12),
               "rotterdam": ([cj / "rotterdam/3-20-DELFSHAVEN.city.json"], 12),
               "vienna": ([cj / "vienna/vienna.jsonl"], 12)}
    total = Calibration()
    for source, (files, n) in samples.items():
        cal = Calibration()
        for path in files:
            for _, mesh in iter_meshes([path], n):
                cal.add(mesh)
        s = cal.summary()
        print(f"{source}: n={s['n']} median {s['median']:.3f} p10 {s['p10']:.3f} "
              f"ranked right {cal.pairs_ranked_right():.1%}")
        assert s["n"] >= n // 2
        total.original += cal.original
        for k, v in cal.broken.items():
            total.broken[k] += v
    print("per breakage:", {k: round(v, 3) for k, v in total.ranked_right().items()})
    assert np.median(total.original) >= 0.95
    assert total.pairs_ranked_right() >= 0.99
