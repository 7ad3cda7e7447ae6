"""The distance math of `cityweaver evaluate` on triangle arrays, against independent oracles.

trimesh's per-pair ``closest_point`` (a separate implementation of the same geometry) is the
oracle for the closest point on a triangle; properties that hold for any surface (translation
bounds, orderings of the metrics, exact offsets of flat triangles) check the sampled metrics.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cityweaver.geo.areas import area_name
from cityweaver.geometry.distances import (
    closest_points_on_triangles,
    distance_metrics,
    nondegenerate,
    point_surface_distance,
    sample_surface,
    triangle_areas,
)
from cityweaver.geometry.volumes import faces_closed, signed_volume

coords = st.floats(-50, 50, allow_nan=False, allow_infinity=False, width=64)


def tri_arrays(min_size: int = 1, max_size: int = 12) -> st.SearchStrategy[np.ndarray]:
    return st.integers(min_size, max_size).flatmap(
        lambda m: arrays(np.float64, (m, 3, 3), elements=coords))


def points_arrays(max_size: int = 40) -> st.SearchStrategy[np.ndarray]:
    return st.integers(1, max_size).flatmap(
        lambda n: arrays(np.float64, (n, 3), elements=st.floats(-80, 80, width=64)))


def good_triangles(tris: np.ndarray) -> np.ndarray:
    """Drop slivers whose closest point is numerically ill-posed for both implementations."""
    t = nondegenerate(tris, rel_eps=1e-4)
    e = np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2)
    return t[(e.min(axis=1) > 1e-3 * e.max(axis=1))] if len(t) else t


@settings(max_examples=150, deadline=None)
@given(tri_arrays(), points_arrays())
def test_closest_point_matches_trimesh(tris: np.ndarray, pts: np.ndarray) -> None:
    tris = good_triangles(tris)
    if len(tris) == 0:
        return
    p = np.repeat(pts, len(tris), axis=0)
    t = np.tile(tris, (len(pts), 1, 1))
    ours = closest_points_on_triangles(p, t[:, 0], t[:, 1], t[:, 2])
    oracle = trimesh.triangles.closest_point(t, p)
    d_ours = np.linalg.norm(p - ours, axis=1)
    d_oracle = np.linalg.norm(p - oracle, axis=1)
    scale = 1.0 + np.abs(t).max()
    assert np.allclose(d_ours, d_oracle, atol=1e-7 * scale)


@settings(max_examples=100, deadline=None)
@given(tri_arrays(2, 30), points_arrays())
def test_surface_distance_is_min_over_triangles(tris: np.ndarray, pts: np.ndarray) -> None:
    """The pruned search returns the nearest triangle's distance, as a full scan does."""
    tris = good_triangles(tris)
    if len(tris) == 0:
        return
    d = point_surface_distance(pts, tris)
    p = np.repeat(pts, len(tris), axis=0)
    t = np.tile(tris, (len(pts), 1, 1))
    full = np.linalg.norm(p - trimesh.triangles.closest_point(t, p), axis=1)
    expected = full.reshape(len(pts), len(tris)).min(axis=1)
    assert np.allclose(d, expected, atol=1e-7 * (1.0 + np.abs(tris).max()))


def test_sampling_is_uniform_by_area_and_deterministic() -> None:
    small = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]  # area 0.5
    big = [[10, 0, 0], [13, 0, 0], [10, 1, 0]]  # area 1.5
    tris = np.array([small, big], dtype=np.float64)
    pts = sample_surface(tris, 20000, seed=3)
    share_small = np.mean(pts[:, 0] < 5)
    assert abs(share_small - 0.25) < 0.02
    assert np.array_equal(pts, sample_surface(tris, 20000, seed=3))
    assert not np.array_equal(pts, sample_surface(tris, 20000, seed=4))
    # every sample lies on the surface it was drawn from
    assert point_surface_distance(pts, tris).max() < 1e-9
    # within one triangle the density is uniform: the quarter nearest the right angle
    # (x + y < 0.5 covers 1/4 of the area) holds a quarter of its points
    inside = pts[pts[:, 0] < 5]
    assert abs(np.mean(inside[:, 0] + inside[:, 1] < 0.5) - 0.25) < 0.03


def test_sampling_refuses_empty_surface() -> None:
    with pytest.raises(ValueError):
        sample_surface(np.zeros((2, 3, 3)), 10, 0)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (3,), elements=st.floats(-3, 3, width=64)),
       st.integers(0, 2**16))
def test_translation_bounds_every_distance(t: np.ndarray, seed: int) -> None:
    """Any point of the moved surface is within |t| of the original (its pre-image)."""
    box = trimesh.creation.box([4.0, 6.0, 3.0]).triangles
    m = distance_metrics(box + t, box, samples=300, seed=seed)
    norm = float(np.linalg.norm(t))
    assert m["hausdorff"] <= norm + 1e-9
    assert m["chamfer"] <= m["rmse"] + 1e-12 <= m["hausdorff"] + 2e-12


@settings(max_examples=40, deadline=None)
@given(st.floats(-5, 5, width=64), st.integers(0, 2**16))
def test_offset_along_normal_is_exact(offset: float, seed: int) -> None:
    """Two parallel congruent squares: every sample projects inside, so d = |offset|."""
    square = np.array([[[0, 0, 0], [10, 0, 0], [10, 10, 0]], [[0, 0, 0], [10, 10, 0], [0, 10, 0]]],
                      dtype=np.float64)
    moved = square + [0, 0, offset]
    m = distance_metrics(moved, square, samples=200, seed=seed)
    for key in ("rmse", "chamfer", "hausdorff"):
        assert m[key] == pytest.approx(abs(offset), abs=1e-9)


def test_identical_surfaces_are_at_distance_zero_even_far_from_origin() -> None:
    box = trimesh.creation.box([12.0, 7.0, 9.0]).triangles + [-37_000.0, 142_000.0, 25.0]
    m = distance_metrics(box, box, samples=1000)
    assert m["rmse"] < 1e-6 and m["hausdorff"] < 1e-6


def test_distance_grows_with_a_roof_raised_above_the_box() -> None:
    """A flat box against the same box with a pyramid roof: RMSE grows with the apex height."""
    box = trimesh.creation.box([10.0, 10.0, 6.0])
    box.apply_translation([0, 0, 3])
    rmse = []
    for h in (0.5, 1.0, 2.0, 4.0):
        v = np.array([[-5, -5, 6], [5, -5, 6], [5, 5, 6], [-5, 5, 6], [0, 0, 6 + h]], float)
        roof = v[[[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]]
        tris = np.concatenate([box.triangles[box.face_normals[:, 2] < 0.5], roof])
        rmse.append(distance_metrics(tris, box.triangles, samples=1500)["rmse"])
    assert all(a < b for a, b in itertools.pairwise(rmse))
    assert rmse[0] > 0.05


def test_volume_and_closedness_of_a_box() -> None:
    box = trimesh.creation.box([2.0, 3.0, 4.0])
    assert signed_volume(box.triangles + 1e5) == pytest.approx(24.0, rel=1e-9)
    assert faces_closed(box.faces)
    assert not faces_closed(box.faces[1:])
    assert triangle_areas(box.triangles).sum() == pytest.approx(2 * (6 + 8 + 12))


@pytest.mark.parametrize("name, area", [
    ("53392546_bldg_6697_2_op.gml", "53392546"),
    ("../x/3-20-DELFSHAVEN.city.json", "3-20-DELFSHAVEN"),
    ("vienna.jsonl", "vienna"),
    ("-", "stdin"),
])
def test_area_names(name: str, area: str) -> None:
    assert area_name(name) == area


def test_far_apart_surfaces_are_measured_exactly() -> None:
    """Every triangle is a candidate when surfaces are far apart; the result is still exact."""
    square = np.array([[[0, 0, 0], [10, 0, 0], [10, 10, 0]], [[0, 0, 0], [10, 10, 0], [0, 10, 0]]],
                      dtype=np.float64)
    box = trimesh.creation.box([10.0, 10.0, 10.0]).subdivide().triangles + [5, 5, 1005]
    d = point_surface_distance(sample_surface(square, 500, 0), box, chunk=50)
    assert np.allclose(d, 1000.0)  # every point lies under the box's bottom face
