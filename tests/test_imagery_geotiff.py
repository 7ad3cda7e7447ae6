"""GeoTIFF tiles through rasterio (GDAL): files rasterio wrote itself, nodata and alpha, and
the real Kaga orthophotos of the corpus."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from rasterio import Affine

from cityweaver.imagery.crop import CropWindow, crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import TileIndex, open_tile, read_pixels


def _write(path, bands: np.ndarray, epsg: int, transform, **extra) -> None:
    count, h, w = bands.shape
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=count,
                       dtype=bands.dtype, crs=f"EPSG:{epsg}", transform=transform,
                       **extra) as ds:
        ds.write(bands)


def test_a_geotiff_written_by_rasterio(tmp_path) -> None:
    """rasterio writes a tiled, LZW-compressed RGB GeoTIFF in EPSG:6677 (west half red, east
    half blue); the index places it where rasterio says and a crop sees both halves."""
    bands = np.zeros((3, 200, 300), np.uint8)
    bands[0, :, :150] = 210
    bands[2, :, 150:] = 190
    path = tmp_path / "ortho.tif"
    _write(path, bands, 6677, Affine(0.25, 0, -30000.0, 0, -0.25, 12000.0), tiled=True,
           blockxsize=64, blockysize=64, compress="lzw")
    tile = open_tile(path)
    assert tile is not None and tile.how == "geotiff" and tile.crs.to_epsg() == 6677
    with rasterio.open(path) as ds:
        b = ds.bounds
    assert tile.bounds == pytest.approx((b.left, b.bottom, b.right, b.top))
    assert tile.bounds == pytest.approx((-30000.0, 11950.0, -29925.0, 12000.0))
    rgb, mask = read_pixels(tile)
    assert mask is None and np.array_equal(np.moveaxis(rgb, -1, 0), bands)
    index = open_tiles(tmp_path)
    assert isinstance(index, TileIndex) and len(index) == 1
    img, cov = crop(index, CropWindow(-29962.5, 11975.0, 40.0), tile.crs, size=32)
    assert cov == 1.0
    assert (img[:, :14, 0] == 210).all() and (img[:, :14, 2] == 0).all()
    assert (img[:, 18:, 2] == 190).all() and (img[:, 18:, 0] == 0).all()


def test_geotiff_nodata_is_no_coverage_and_16_bit_is_stretched(tmp_path) -> None:
    """A single-band uint16 GeoTIFF with nodata 0 on its north half: crops there are not
    covered; the data half is grey, stretched from its minimum to its maximum."""
    band = np.full((1, 100, 100), 1000, np.uint16)
    band[0, 50:, 50:] = 3000
    band[0, :50] = 0
    path = tmp_path / "dem_like.tif"
    _write(path, band, 6677, Affine(1.0, 0, 0.0, 0, -1.0, 100.0), nodata=0)
    index = TileIndex(tmp_path)
    rgb, mask = read_pixels(index.tiles[0])
    assert mask is not None and not mask[:50].any() and mask[50:].all()
    assert (rgb[60, 10] == 0).all() and (rgb[60, 90] == 255).all()  # 1000 → 0, 3000 → 255
    crs = index.tiles[0].crs
    _, cov = crop(index, CropWindow(50.0, 50.0, 100.0), crs, size=20)
    assert cov == pytest.approx(0.5)
    _, none = crop(index, CropWindow(50.0, 80.0, 30.0), crs, size=20)
    assert none == 0.0


def test_the_real_kaga_orthophotos(corpus) -> None:
    """The corpus's two real GeoTIFF tiles of Kaga are placed as rasterio places them."""
    folder = corpus / "imagery" / "kaga"
    if not folder.is_dir():
        pytest.skip("no corpus imagery")
    index = TileIndex(folder)
    assert len(index) == 2 and not index.unplaced
    for tile in index:
        with rasterio.open(tile.path) as ds:
            b = ds.bounds
            assert tile.crs.to_epsg() == ds.crs.to_epsg()
            assert (tile.width, tile.height) == (ds.width, ds.height)
        assert tile.bounds == pytest.approx((b.left, b.bottom, b.right, b.top))
        cx, cy = (b.left + b.right) / 2, (b.bottom + b.top) / 2
        side = (b.right - b.left) / 4  # the tiles are in JGD2011 lon/lat (EPSG:6668)
        img, cov = crop(index, CropWindow(cx, cy, side), tile.crs, size=32)
        assert cov == 1.0 and img.std() > 5  # a real photo, not a blank


@pytest.mark.parametrize("dtype", ["uint8", "uint16"])
def test_window_reads_equal_whole_reads(tmp_path, dtype) -> None:
    """A large GeoTIFF is read window by window (here every GeoTIFF, whole_read_pixels=0):
    crops, coverage and the 16-bit stretch are exactly those of reading it whole."""
    rng = np.random.default_rng(3)
    h, w = 300, 500
    yy, xx = np.mgrid[0:h, 0:w]
    scale = 255 if dtype == "uint8" else 4000
    base = (xx / w * 0.6 + yy / h * 0.3) * scale + rng.integers(0, scale // 10, (h, w))
    bands = np.stack([base, base[::-1], base[:, ::-1]]).astype(dtype)
    bands[:, :40, :60] = 0  # a nodata corner
    _write(tmp_path / "big.tif", bands, 6677, Affine(0.2, 0, 1000.0, 0, -0.2, 2000.0),
           tiled=True, blockxsize=128, blockysize=128, nodata=0)
    whole, windowed = TileIndex(tmp_path), TileIndex(tmp_path, whole_read_pixels=0)
    crs = whole.tiles[0].crs
    for cx, cy, side in ((1050.0, 1970.0, 20.0), (1005.0, 1996.0, 12.0), (1099.0, 1941.0, 3.0),
                         (1050.0, 1970.0, 100.0)):
        a, cov_a = crop(whole, CropWindow(cx, cy, side), crs, 48)
        b, cov_b = crop(windowed, CropWindow(cx, cy, side), crs, 48)
        assert cov_a == cov_b and np.array_equal(a, b), (cx, cy, side)
    assert crop(whole, CropWindow(1005.0, 1996.0, 12.0), crs, 48)[1] < 1.0  # the corner
