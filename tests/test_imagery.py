"""Tile index (world files, GeoTIFF tags, mesh-code names), crops, and the z-buffer renderer."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from cityweaver.geo import meshcode
from cityweaver.geometry.raster import zbuffer
from cityweaver.imagery.crop import CropWindow, building_crop, crop
from cityweaver.imagery.tiles import TileIndex, open_tile, read_world_file, world_file_text


def _write_tile(folder, name, rgb, size, affine, prj_epsg=None):
    img = np.zeros((size[1], size[0], 3), np.uint8) + np.asarray(rgb, np.uint8)
    Image.fromarray(img).save(folder / f"{name}.png")
    (folder / f"{name}.pgw").write_text(world_file_text(affine))
    if prj_epsg:
        import pyproj

        (folder / f"{name}.prj").write_text(pyproj.CRS.from_epsg(prj_epsg).to_wkt())


def test_world_file_roundtrip(tmp_path) -> None:
    aff = np.array([[0.25, 0.0, 1000.125], [0.0, -0.25, 2999.875]])
    (tmp_path / "a.pgw").write_text(world_file_text(aff))
    assert np.array_equal(read_world_file(tmp_path / "a.pgw"), aff)
    _write_tile(tmp_path, "a", (1, 2, 3), (40, 20), aff)
    tile = open_tile(tmp_path / "a.png")
    assert tile.bounds == pytest.approx((1000.0, 2995.0, 1010.0, 3000.0))
    col, row = tile.to_pixel(*tile.to_world(np.array([3.0, 7.5]), np.array([1.0, 19.0])))
    assert col == pytest.approx([3.0, 7.5]) and row == pytest.approx([1.0, 19.0])
    (tmp_path / "bad.pgw").write_text("1\n2\n3\n")
    from cityweaver.errors import InputError

    with pytest.raises(InputError, match="6 numbers"):
        read_world_file(tmp_path / "bad.pgw")


def test_meshcode_named_tile(tmp_path, capsys) -> None:
    Image.new("RGB", (90, 60)).save(tmp_path / "53394525.jpg")
    Image.new("RGB", (10, 10)).save(tmp_path / "holiday.jpg")
    index = TileIndex(tmp_path)
    assert "cityweaver: warning: 1 image(s)" in capsys.readouterr().err  # holiday.jpg
    assert len(index) == 1
    tile = index.tiles[0]
    b = meshcode.bounds("53394525")
    assert tile.how == "meshcode" and tile.crs.to_epsg() == 6668
    assert tile.bounds == pytest.approx((b.west, b.south, b.east, b.north))


def test_geotiff_tags_written_by_pillow_read_through_rasterio(tmp_path) -> None:
    """A GeoTIFF whose tags another program wrote (Pillow, by hand) is placed by rasterio."""
    from PIL import TiffImagePlugin

    info = TiffImagePlugin.ImageFileDirectory_v2()
    info[33550] = (0.5, 0.5, 0.0)  # ModelPixelScale
    info[33922] = (0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0)  # tiepoint: UL pixel corner
    info[34735] = (1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 6677)  # projected, EPSG:6677
    Image.new("RGB", (100, 80), (9, 9, 9)).save(tmp_path / "ortho.tif", tiffinfo=info)
    tile = open_tile(tmp_path / "ortho.tif")
    assert tile is not None and tile.how == "geotiff"
    assert tile.crs.to_epsg() == 6677
    assert tile.bounds == pytest.approx((500000.0, 3999960.0, 500050.0, 4000000.0))


def test_crop_stitches_two_tiles_and_reprojects(tmp_path) -> None:
    """A window over the seam of two tiles in EPSG:6677 is red on the left, blue on the right,
    also when the buildings are in another CRS (EPSG:6668 lon/lat)."""
    _write_tile(tmp_path, "west", (220, 0, 0), (100, 100),
                np.array([[1.0, 0, -100 + 0.5], [0, -1.0, 100 - 0.5]]), 6677)
    _write_tile(tmp_path, "east", (0, 0, 220), (100, 100),
                np.array([[1.0, 0, 0 + 0.5], [0, -1.0, 100 - 0.5]]), 6677)
    index = TileIndex(tmp_path)
    img, cov = crop(index, CropWindow(0.0, 50.0, 40.0), index.tiles[0].crs, size=32)
    assert cov == 1.0
    assert (img[:, :15, 0] > 200).all() and (img[:, :15, 2] == 0).all()
    assert (img[:, 17:, 2] > 200).all() and (img[:, 17:, 0] == 0).all()
    import pyproj

    crs6668 = pyproj.CRS.from_epsg(6668)
    tr = pyproj.Transformer.from_crs(6677, 6668, always_xy=True)
    lon0, lat0 = tr.transform(-10.0, 50.0)
    lon1, _ = tr.transform(10.0, 50.0)
    fp = shapely.box(lon0, lat0 - 1e-5, lon1, lat0 + 1e-5)
    img2, ok = building_crop(index, fp, crs6668, size=32, margin=0.0)
    assert ok
    assert img2[:, :14, 0].mean() > 200 and img2[:, 18:, 2].mean() > 200
    # outside every tile: no image
    img3, ok = building_crop(index, shapely.box(5000, 5000, 5010, 5010), None)
    assert not ok and not img3.any()


def test_zbuffer_highest_wins() -> None:
    # two low triangles tile the 10 x 10 square; a higher one covers its upper-right half
    uv = np.array([[[0, 0], [10, 0], [0, 10]], [[10, 0], [10, 10], [0, 10]],
                   [[0, 0], [10, 0], [10, 10]]], float)
    z = np.array([[1.0, 1, 1], [1.0, 1, 1], [2.0, 2, 2]])
    top = zbuffer(uv, z, 10, 10)
    assert (top >= 0).all()
    rows, cols = np.mgrid[0:10, 0:10] + 0.5
    assert (top[cols > rows + 0.01] == 2).all()
    assert (top[cols < rows - 0.01] != 2).all()
    assert (zbuffer(uv[:, ::-1], z, 10, 10) == top).all()  # orientation does not matter


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 60), min_size=6, max_size=6), st.sampled_from([1 << 8, 1 << 22]))
def test_zbuffer_area(coords, chunk) -> None:
    """Covered pixels ≈ triangle area (within the perimeter), whatever the chunking."""
    t = np.array(coords).reshape(1, 3, 2)
    d1, d2 = t[0, 1] - t[0, 0], t[0, 2] - t[0, 0]
    area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])
    per = sum(np.linalg.norm(t[0, i] - t[0, (i + 1) % 3]) for i in range(3))
    top = zbuffer(t, np.zeros((1, 3)), 64, 64, chunk=chunk)
    assert abs((top == 0).sum() - area) <= per + 2
    many = np.repeat(t, 5, axis=0) + np.arange(5)[:, None, None] * 0.0
    z = np.arange(5, dtype=float)[:, None].repeat(3, 1)
    top5 = zbuffer(many, z, 64, 64, chunk=chunk)
    assert set(np.unique(top5)) <= {-1, 4}


def test_unknown_crs_points_only_meet_unknown_crs_tiles(tmp_path) -> None:
    aff = np.array([[1.0, 0, 0.5], [0, -1.0, 99.5]])
    _write_tile(tmp_path, "known", (200, 0, 0), (100, 100), aff, 28992)
    _write_tile(tmp_path, "local", (0, 200, 0), (100, 100), aff)
    index = TileIndex(tmp_path)
    img, cov = crop(index, CropWindow(50.0, 50.0, 20.0), None, size=8)
    assert cov == 1 and (img[..., 1] > 150).all()  # the local tile, not the EPSG:28992 one
    import pyproj

    img, cov = crop(index, CropWindow(50.0, 50.0, 20.0), pyproj.CRS.from_epsg(28992), size=8)
    assert cov == 1 and (img[..., 0] > 150).all()  # the known-CRS tile first
