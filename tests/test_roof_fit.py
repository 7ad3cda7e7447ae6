"""Fitting roof structures to height maps: known roofs are recovered; real ground truth's
ceiling (the oracle) on a real file."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from cityweaver.data.roof_inputs import window_of
from cityweaver.geometry import SURFACE_GROUND
from cityweaver.geometry.raster import surface_heights
from cityweaver.geometry.roof_fit import (
    RoofFitter,
    fit_rise,
    fit_rises,
    fit_roofs,
    otsu,
    outline_rect,
    wing_cuts,
)
from cityweaver.geometry.roof_primitives import Primitive, Rect, roof_function
from cityweaver.geometry.roof_types import is_pitched


def _grid(fp: Polygon, size: int = 48) -> tuple[np.ndarray, np.ndarray]:
    import shapely

    win = window_of(fp)
    x, y = win.grid(size)
    return np.stack([x, y], -1), shapely.contains_xy(fp, x, y)


@given(st.floats(-5, 5), st.floats(0.5, 10), st.floats(0, 1))
def test_fit_rise_recovers_eave_and_ridge(e, rise, noise):
    phi = np.linspace(0, 1, 200)
    z = e + rise * phi + noise * 1e-3 * np.sin(np.arange(200))
    fe, fr, err = fit_rise(phi, z)
    assert fe == pytest.approx(e, abs=2e-3) and fr == pytest.approx(e + rise, abs=2e-3)
    assert err < 2e-3


@pytest.mark.parametrize(("kind", "across"), [("flat", False), ("gable", False),
                                              ("gable", True), ("hip", False), ("shed", False),
                                              ("pyramid", False)])
@settings(max_examples=20, deadline=None)
@given(ang=st.floats(0, math.pi), e=st.floats(2, 10), rise=st.floats(1.5, 6))
def test_a_known_roof_is_fitted_back(kind, across, ang, e, rise):
    w, d = 14.0, 8.0
    c, s = math.cos(ang), math.sin(ang)
    fp = Polygon([(x * c - y * s, x * s + y * c) for x, y in [(0, 0), (w, 0), (w, d), (0, d)]])
    rect = outline_rect(fp)
    true = Primitive(kind, rect.turned() if across else rect, e, e + (0 if kind == "flat"
                                                                  else rise))
    xy, mask = _grid(fp)
    z, _ = roof_function([true], xy.reshape(-1, 2))
    fits = fit_roofs(fp, xy, mask, z.reshape(mask.shape))
    best = fits[0]
    assert best.kind == kind
    if kind in ("gable", "hip"):
        assert best.across == across
    assert best.rmse < 0.05
    top, _ = roof_function(list(best.prims), xy[mask])
    assert top.max() == pytest.approx(z.reshape(mask.shape)[mask].max(), abs=0.1)


def test_two_levels_are_found_for_a_house_with_a_low_annex():
    fp = Polygon([(0, 0), (16, 0), (16, 10), (0, 10)])
    base = Primitive("flat", outline_rect(fp), 3.0, 3.0)
    main = Primitive("gable", Rect(5, 5, 1, 0, 5, 5), 5.0, 8.0)
    xy, mask = _grid(fp, 64)
    z, _ = roof_function([base, main], xy.reshape(-1, 2))
    best = fit_roofs(fp, xy, mask, z.reshape(mask.shape))[0]
    assert best.two_level and best.kind == "gable" and best.rmse < 0.2


def _rotated(points: list[tuple[float, float]], ang: float) -> Polygon:
    c, s = math.cos(ang), math.sin(ang)
    return Polygon([(x * c - y * s, x * s + y * c) for x, y in points])


@settings(max_examples=15, deadline=None)
@given(ang=st.floats(0, math.pi), length=st.floats(12, 20), width=st.floats(5, 8),
       arm=st.floats(5, 10), e=st.floats(2, 8), rise=st.floats(1.5, 5))
def test_an_l_shaped_cross_gable_is_fitted_by_two_wings_and_built_valid(ang, length, width,
                                                                         arm, e, rise):
    """An L plan: a gabled body and a gabled wing at right angles, ridges at one height, the
    wing's roof running over the corner to meet the body's in valleys. No single shape over
    the outline rectangle follows it; the two-wing structure does, and its solid is a valid
    closed LoD2.0 solid by the validator."""
    from cityweaver.generate.roofs import build_roof
    from cityweaver.generate.scoring import safe_score

    c, s = math.cos(ang), math.sin(ang)
    fp = _rotated([(0, 0), (length, 0), (length, width + arm), (length - width, width + arm),
                   (length - width, width), (0, width)], ang)
    u, v = np.array([c, s]), np.array([-s, c])

    def at(x: float, y: float) -> tuple[float, float]:
        p = x * u + y * v
        return float(p[0]), float(p[1])

    body = Primitive("gable", Rect(*at(length / 2, width / 2), c, s, length / 2, width / 2),
                     e, e + rise)
    wing = Primitive("gable", Rect(*at(length - width / 2, (width + arm) / 2), -s, c,
                                   (width + arm) / 2, width / 2), e, e + rise)
    xy, mask = _grid(fp, 64)
    z, _ = roof_function([body, wing], xy.reshape(-1, 2))
    z = z.reshape(mask.shape)
    fitter = RoofFitter(fp, xy, mask, z)
    assert wing_cuts(fp, np.array([fitter.rect0.ux, fitter.rect0.uy]))
    best = min(fitter.wings(), key=lambda f: f.rmse)
    assert best.wings and best.kind == "gable" and best.rmse < 0.05
    assert min(f.rmse for f in fitter.one_level()) > best.rmse + 0.2
    shell = build_roof(fp, 0.0, best)
    assert shell is not None
    _, errors = safe_score(shell, fp, "L")
    assert errors == []


@settings(max_examples=30, deadline=None)
@given(ang=st.floats(0, 2 * math.pi), a=st.floats(2, 20), b=st.floats(2, 20),
       seed=st.integers(0, 2**16))
def test_the_shapes_height_maps_at_once_are_each_primitives_own(ang, a, b, seed):
    """RoofFitter evaluates every shape's planes in one pass; each row is exactly what that
    shape's own Primitive.height gives, inside and outside the rectangle."""
    fp = _rotated([(0, 0), (2 * a, 0), (2 * a, 2 * b), (0, 2 * b)], ang)
    pts = np.random.default_rng(seed).uniform(-3, 2 * max(a, b) + 3, size=(300, 2))
    fitter = RoofFitter(fp, pts[:, None, :], np.ones((300, 1), bool), np.zeros((300, 1)))
    named, phi = fitter.outline_shapes()
    for (_, prim), row in zip(named, phi, strict=True):
        np.testing.assert_allclose(row, prim.height(pts), rtol=0, atol=1e-9)


def test_a_rectangle_has_no_wing_cuts():
    fp = _rotated([(0, 0), (14, 0), (14, 8), (0, 8)], 0.4)
    assert wing_cuts(fp, np.array([math.cos(0.4), math.sin(0.4)])) == []


def test_otsu_splits_two_levels_and_not_one():
    z = np.r_[np.full(100, 3.0), np.full(60, 8.0)] + np.linspace(0, 0.2, 160)
    thr = otsu(z)
    assert thr is not None and np.array_equal(z > thr, np.arange(160) >= 100)
    assert otsu(np.full(100, 3.0)) is None


NRW_TILE = "citygml-de/nrw/LoD2_32_280_5657_1_NW.gml"


def _height_maps(path, size: int, min_area: float, clean: bool = False,
                 features: int | None = None):
    """(object, its LoD2 mesh, footprint, grid points, footprint mask, ground-truth height map
    at ``size`` x ``size``) of every LoD2 object of the file (its first ``features``
    features) with a footprint of ``min_area`` m² or more; ``clean``: the footprint cleaned
    as the generator cleans it."""
    from itertools import islice

    from cityweaver.geometry.footprint import clean_footprint, footprint
    from cityweaver.geometry.mesh import mesh_from_geometry, pick_geometry
    from cityweaver.io.inputs import open_buildings

    for feature in islice(open_buildings([path]), features):
        for obj in feature.city_objects.values():
            gi = pick_geometry(obj, 2)
            if gi is None:
                continue
            mesh = mesh_from_geometry(obj["geometry"][gi], feature.vertices)
            fp = footprint(mesh)
            if fp.is_empty or fp.area < min_area:
                continue
            if clean:
                fp = clean_footprint(fp)
            win = window_of(fp)
            tris = mesh.vertices[mesh.faces[np.asarray(mesh.face_type) != SURFACE_GROUND]]
            z = surface_heights(tris, win.cx - win.side / 2, win.cy + win.side / 2,
                                win.side / size, size)
            xy, mask = _grid(fp, size)
            yield obj, mesh, fp, xy, mask, z


def _nrw_height_maps(corpus, size: int):
    """:func:`_height_maps` of the NRW tile, footprints of 10 m² or more."""
    return _height_maps(corpus / NRW_TILE, size, 10)


def test_oracle_on_real_nrw_ground_truth(corpus):
    """The representation's ceiling on a real NRW tile: fitted to each ground truth's own
    height map, the best structure's height RMSE is small, and its kind agrees with the AdV
    roofType the tile carries for nearly every flat and gable roof."""
    from cityweaver.geometry.roof_types import adv_class

    rmse, agree = [], []
    for obj, mesh, fp, xy, mask, z in _nrw_height_maps(corpus, 64):
        fits = fit_roofs(fp, xy, mask, z)
        if not fits:
            continue
        rmse.append(fits[0].rmse)
        cls = adv_class((obj.get("attributes") or {}).get("roofType"))
        if cls in ("flat", "gable"):
            agree.append(fits[0].kind == cls or (cls == "flat") != is_pitched(mesh))
    assert len(rmse) > 50
    assert np.median(rmse) < 0.1
    assert np.mean(agree) > 0.9


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, 12.5]))
def test_all_shapes_at_once_match_one_least_squares_each(seed, top):
    """fit_rises (the closed-form normal equations, every shape in one pass) gives what a
    least-squares solve per shape gives: the same eave, ridge and error, inf where r < e."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 300))
    phi = np.clip(rng.random((4, n)) * rng.uniform(0.2, 2) - rng.uniform(0, 0.5), 0, 1)
    phi[0] = 1.0  # a flat shape: constant phi
    z = rng.normal(10, 3, n)
    es, rs, errs = fit_rises(phi, z, top)
    for k in range(4):
        if np.ptp(phi[k]) < 1e-9:
            level = float(np.mean(z)) if top is None else top
            assert es[k] == pytest.approx(level) and rs[k] == pytest.approx(level)
            continue
        if top is None:
            e, r = np.linalg.lstsq(np.stack([1 - phi[k], phi[k]], 1), z, rcond=None)[0]
        else:
            w = 1 - phi[k]
            e, r = float(np.sum(w * (z - top * phi[k])) / np.sum(w * w)), top
        if r < e:
            assert errs[k] == math.inf
            continue
        resid = z - e * (1 - phi[k]) - r * phi[k]
        assert es[k] == pytest.approx(e, abs=1e-8) and rs[k] == pytest.approx(r, abs=1e-8)
        assert errs[k] == pytest.approx(float(np.sqrt(np.mean(resid**2))), abs=1e-8)


@pytest.mark.parametrize("gate", [None, 0.5])
def test_pruned_ranking_keeps_the_same_candidates_on_real_roofs(corpus, gate):
    """The generator fits a two-level or two-wing shape only where its likelihood term can still
    reach the candidates (ranked_fits): on real NRW ground-truth height maps, under many random
    model predictions, its best candidates and their order are those of fitting every structure.
    With the kind head deciding flat against pitched (``flat_above``), the first candidate is of
    the class the head chose wherever a structure of that class fits."""
    from itertools import islice

    from cityweaver.generate.roofs import RoofChoice, rank, ranked_fits
    from cityweaver.geometry.roof_primitives import KINDS

    choice = RoofChoice(flat_above=gate)
    rng = np.random.default_rng(7)
    checked = pruned = 0
    for _obj, _mesh, fp, xy, mask, z in islice(_nrw_height_maps(corpus, 48), 40):
        for _ in range(3):
            pred = {"kind": rng.dirichlet(np.full(len(KINDS), 0.3)),
                    "axis": rng.dirichlet([0.5, 0.5]), "levels": rng.dirichlet([0.5, 0.5])}
            every = sorted(fit_roofs(fp, xy, mask, z) + RoofFitter(fp, xy, mask, z).wings(),
                           key=lambda f: rank(f, pred, choice))
            some = sorted(ranked_fits(fp, xy, mask, z, None, pred, 4, choice),
                          key=lambda f: rank(f, pred, choice))
            assert [f.name for f in some[:4]] == [f.name for f in every[:4]]
            assert [f.rmse for f in some[:4]] == pytest.approx([f.rmse for f in every[:4]])
            head_flat = pred["kind"][KINDS.index("flat")] > (gate or 0)
            if gate is not None and any((f.kind == "flat") == head_flat for f in every):
                assert (some[0].kind == "flat") == head_flat
            pruned += len(every) - len(some)
        checked += 1
    assert checked == 40
    assert pruned > 0  # the bound does cut work on real roofs


@settings(max_examples=20, deadline=None)
@given(ang=st.floats(0, math.pi), level=st.floats(2, 10), rise=st.floats(0.5, 4),
       known_top=st.booleans())
def test_a_declared_pitched_roof_gets_pitched_fits_on_a_flat_height_map(ang, level, rise,
                                                                         known_top):
    """A flat height map has no rise a pitched fit keeps; ``at_rise`` still gives each asked
    kind, ridge at the top (the known top, else the highest height), eaves ``rise`` lower."""
    c, s = math.cos(ang), math.sin(ang)
    fp = Polygon([(x * c - y * s, x * s + y * c) for x, y in [(0, 0), (12, 0), (12, 7), (0, 7)]])
    xy, mask = _grid(fp)
    z = np.full(mask.shape, level)
    top = level if known_top else None
    fitter = RoofFitter(fp, xy, mask, z, top=top)
    assert all(f.kind == "flat" for f in fitter.one_level())
    fits = fitter.at_rise({"gable": rise, "shed": rise})
    assert {f.kind for f in fits} == {"gable", "shed"}
    for f in fits:
        assert f.main.r == pytest.approx(level) and f.main.r - f.main.e == pytest.approx(rise)
        heights, _ = roof_function(list(f.prims), xy[mask])
        assert f.rmse == pytest.approx(float(np.sqrt(np.mean((heights - level) ** 2))),
                                       rel=0.05, abs=0.02)


MATSUMOTO = "plateau/20202_matsumoto-shi/54372786_bldg_6697_op.zip"


def test_two_wings_lower_the_ceiling_on_real_plateau_plans_and_build_valid(corpus):
    """On real Matsumoto ground truth (a training mesh), among the buildings whose footprint
    has a concave corner: fitting two wings as well lowers the representation's ceiling (the
    best structure's RMSE to each building's own height map), wins on a share of them, and
    every winning two-wing roof builds into a solid the validator passes; a flat main wing
    only ever has a flat wing beside it."""
    from cityweaver.generate.roofs import build_roof
    from cityweaver.generate.scoring import safe_score
    from cityweaver.geometry.roof_fit import RoofFit

    one, both, won, valid = [], [], 0, 0
    for _obj, mesh, fp, xy, mask, z in _height_maps(corpus / MATSUMOTO, 48, 30, clean=True,
                                                     features=300):
        fitter = RoofFitter(fp, xy, mask, z)
        fits = fit_roofs(fp, xy, mask, z)
        if not fits or not wing_cuts(fp, np.array([fitter.rect0.ux, fitter.rect0.uy])):
            continue
        wings = fitter.wings()
        assert all(f.prims[0].kind == "flat" for f in wings if f.kind == "flat")
        best = min(fits + wings, key=RoofFit.score)
        one.append(fits[0].rmse)
        both.append(best.rmse)
        if best.wings:
            won += 1
            shell = build_roof(fp, float(mesh.vertices[:, 2].min()), best)
            valid += shell is not None and not safe_score(shell, fp, "w")[1]
    assert len(one) > 80
    assert np.mean(both) < np.mean(one) - 0.02
    assert won >= 10 and valid == won
