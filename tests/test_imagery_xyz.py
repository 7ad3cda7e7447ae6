"""XYZ web-map tiles (``{z}/{x}/{y}``, EPSG:3857): the tile arithmetic, a pyramid cut from the
stand-in ortho of ``data/samples/tiles/``, crops from it against crops from the world-file
tile, and ``generate --images`` on it."""

from __future__ import annotations

import json
import math

import numpy as np
import pyproj
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from cityweaver.cli import main
from cityweaver.errors import InputError
from cityweaver.generate import DEFAULT_ROOF_MODEL, GenerateOptions
from cityweaver.generate.methods import create
from cityweaver.generate.roofs import RoofChoice
from cityweaver.geometry.targets import building_input, generation_targets
from cityweaver.imagery.crop import CropWindow, building_crop, crop
from cityweaver.imagery.sources import open_tiles
from cityweaver.imagery.tiles import TileIndex, parse_crs
from cityweaver.imagery.xyz import (
    HALF_WORLD,
    XYZTiles,
    tile_affine,
    tile_bounds,
    tile_of,
    tile_span,
    write_pyramid,
    zoom_for,
)
from cityweaver.io.inputs import open_buildings

SAMPLE = "osaka_51357382.city.json"
MERC = pyproj.Transformer.from_crs(4326, 3857, always_xy=True)


def _slippy(lon: float, lat: float, z: int) -> tuple[float, float]:
    """The OSM wiki's formula for the fractional tile position of lon/lat (not our code)."""
    n = 2 ** z
    r = math.radians(lat)
    return n * (lon + 180) / 360, n * (1 - math.asinh(math.tan(r)) / math.pi) / 2


@settings(max_examples=200, deadline=None)
@given(st.floats(-179.9, 179.9), st.floats(-85.0, 85.0), st.integers(0, 22))
def test_tile_of_agrees_with_the_slippy_map_formula(lon, lat, z) -> None:
    fx, fy = _slippy(lon, lat, z)
    if min(abs(fx - round(fx)), abs(fy - round(fy))) < 1e-6:
        return  # on a tile edge: either side is right
    mx, my = MERC.transform(lon, lat)
    tx, ty = tile_of([mx], [my], z)
    assert (int(tx[0]), int(ty[0])) == (math.floor(fx), math.floor(fy))
    xmin, ymin, xmax, ymax = tile_bounds(z, int(tx[0]), int(ty[0]))
    assert xmin <= mx <= xmax and ymin <= my <= ymax


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 24).flatmap(lambda z: st.tuples(
    st.just(z), st.integers(0, 2 ** z - 1), st.integers(0, 2 ** z - 1))))
def test_tile_bounds_affine_and_neighbours(zxy) -> None:
    z, x, y = zxy
    xmin, ymin, xmax, ymax = tile_bounds(z, x, y)
    assert xmax - xmin == pytest.approx(tile_span(z)) and ymax - ymin == pytest.approx(
        tile_span(z))
    assert xmin >= -HALF_WORLD - 1e-6 and xmax <= HALF_WORLD + 1e-6
    if x + 1 < 2 ** z:  # the east neighbour starts where this tile ends
        assert tile_bounds(z, x + 1, y)[0] == pytest.approx(xmax, abs=1e-6)
    if y + 1 < 2 ** z:  # y counts southwards
        assert tile_bounds(z, x, y + 1)[3] == pytest.approx(ymin, abs=1e-6)
    a = tile_affine(z, x, y, 256, 256)
    (sx, _, cx), (_, sy, cy) = a
    assert cx - sx / 2 == pytest.approx(xmin) and cy - sy / 2 == pytest.approx(ymax)
    assert cx + 255.5 * sx == pytest.approx(xmax) and cy + 255.5 * sy == pytest.approx(ymin)


@given(st.floats(0.01, 1e5))
def test_zoom_for_is_the_coarsest_level_at_least_as_fine(pixel_m) -> None:
    z = zoom_for(pixel_m)
    assert tile_span(z) / 256 <= pixel_m * (1 + 1e-9) or z == 30
    assert z == 0 or tile_span(z - 1) / 256 > pixel_m


# ----- a pyramid from the stand-in ortho ---------------------------------------------------
@pytest.fixture(scope="module")
def osaka(samples):
    stream = open_buildings([samples / SAMPLE])
    feats = list(stream)
    return feats, parse_crs(stream.epsg)


@pytest.fixture(scope="module")
def pyramid(samples, osaka, tmp_path_factory):
    """z19 and z18 tiles over the four Osaka sample buildings (and 60 m around them)."""
    feats, crs = osaka
    xy = np.concatenate([f.vertices[:, :2] for f in feats])
    to_ll = pyproj.Transformer.from_crs(crs, 4326, always_xy=True)
    bbox = to_ll.transform_bounds(*(xy.min(axis=0) - 60), *(xy.max(axis=0) + 60))
    out = tmp_path_factory.mktemp("xyz") / "xyz"
    s = write_pyramid(TileIndex(samples / "tiles"), out, zoom=19, min_zoom=18, bbox=bbox)
    assert s.zoom == 19 and s.tiles[19] > 4 and s.tiles[18] > 1
    return out


def test_pyramid_tiles_lie_at_their_web_mercator_place(samples, pyramid) -> None:
    """Every pixel of a written z19 tile, placed by the slippy-map formula (lon/lat of its
    centre) and looked up in the world-file tile, has the world-file tile's colour."""
    src = TileIndex(samples / "tiles").tiles[0]
    src_px = np.asarray(Image.open(src.path).convert("RGB")).astype(float)
    n = 2 ** 19
    files = sorted((pyramid / "19").glob("*/*.png"))
    assert files
    diffs = []
    for path in files[:: max(1, len(files) // 4)]:
        x, y = int(path.parent.name), int(path.stem)
        rgba = np.asarray(Image.open(path))
        assert rgba.shape == (256, 256, 4)
        cols, rows = np.meshgrid(np.arange(256), np.arange(256))
        lon = (x + (cols + 0.5) / 256) / n * 360 - 180
        lat = np.degrees(np.arctan(np.sinh(np.pi * (1 - 2 * (y + (rows + 0.5) / 256) / n))))
        c, r = src.to_pixel(lon, lat)  # the world file is in JGD2011 lon/lat (EPSG:6668)
        ok = (rgba[..., 3] == 255) & (c > 1) & (r > 1) & (c < src.width - 2) & (
            r < src.height - 2)
        if ok.sum() < 1000:  # a tile at the edge of the box
            continue
        nearest = src_px[np.rint(r[ok]).astype(int), np.rint(c[ok]).astype(int)]
        diffs.append(np.abs(rgba[..., :3][ok] - nearest).mean())
    # bilinear against nearest on a 0.5 m ortho: a few grey levels; one pixel off: tens
    assert len(diffs) >= 3 and max(diffs) < 6, diffs


def test_coarser_levels_average_their_children(pyramid) -> None:
    """Each z18 pixel is the mean of the 2 x 2 z19 pixels under it (where all are opaque)."""
    checked = 0
    for path in sorted((pyramid / "18").glob("*/*.png"))[:4]:
        x, y = int(path.parent.name), int(path.stem)
        parent = np.asarray(Image.open(path)).astype(float)
        full = np.zeros((512, 512, 4))
        for r in range(2):
            for c in range(2):
                kid = pyramid / "19" / str(2 * x + c) / f"{2 * y + r}.png"
                if kid.is_file():
                    full[r * 256:(r + 1) * 256, c * 256:(c + 1) * 256] = np.asarray(
                        Image.open(kid))
        blocks = full.reshape(256, 2, 256, 2, 4)
        opaque = (blocks[..., 3] == 255).all(axis=(1, 3))
        mean = blocks[..., :3].mean(axis=(1, 3))
        assert np.abs(parent[..., :3][opaque] - mean[opaque]).max() <= 0.5 + 1e-9
        assert (parent[..., 3][~(blocks[..., 3] > 0).any(axis=(1, 3))] == 0).all()
        checked += int(opaque.sum())
    assert checked > 10000


def test_open_tiles_picks_the_highest_zoom_or_the_one_asked(pyramid, samples) -> None:
    top = open_tiles(pyramid)
    assert isinstance(top, XYZTiles) and top.zoom == 19 and top.levels == [18, 19]
    assert open_tiles(pyramid, zoom=18).zoom == 18
    with pytest.raises(InputError, match="zoom levels present: 18, 19"):
        open_tiles(pyramid, zoom=17)
    with pytest.raises(InputError, match="--zoom is for"):
        open_tiles(samples / "tiles", zoom=18)
    assert isinstance(open_tiles(samples / "tiles"), TileIndex)
    level = open_tiles(pyramid / "18")  # a zoom level's own folder
    assert isinstance(level, XYZTiles) and level.zoom == 18 and len(level) == len(
        open_tiles(pyramid, zoom=18))
    with pytest.raises(InputError, match="another level"):
        open_tiles(pyramid / "18", zoom=19)
    tile = next(iter(top))
    x, y = int(tile.path.parent.name), int(tile.path.stem)
    assert tile.bounds == pytest.approx(tile_bounds(19, x, y))
    assert tile.crs.to_epsg() == 3857


def _best_shift(a: np.ndarray, b: np.ndarray, reach: int = 3) -> tuple[int, int, float]:
    """The integer shift (dx, dy) of ``a`` that best matches ``b`` (mean abs difference)."""
    m = reach
    core = b.astype(float)[m:-m, m:-m]
    scores = [(float(np.abs(np.roll(a.astype(float), (dy, dx), (0, 1))[m:-m, m:-m]
                            - core).mean()), dx, dy)
              for dx in range(-reach, reach + 1) for dy in range(-reach, reach + 1)]
    err, dx, dy = min(scores)
    return dx, dy, err


def test_crops_from_the_pyramid_equal_the_world_file_crops(samples, osaka, pyramid) -> None:
    """Each building's 64-pixel crop from the z19 pyramid equals its crop from the world-file
    tile within one pixel: the best-matching shift is at most one pixel, and unshifted the
    crops differ by a few grey levels where a 3-pixel offset differs far more. The same for a
    120 m window that spans several tiles (stitching)."""
    feats, crs = osaka
    wf, xyz = TileIndex(samples / "tiles"), open_tiles(pyramid)
    for level in (open_tiles(pyramid), open_tiles(pyramid, zoom=18)):  # z18: halved z19
        for f in feats:
            fp = building_input(f, generation_targets(f)[0]).footprint
            a, ok_a = building_crop(wf, fp, crs)
            b, ok_b = building_crop(level, fp, crs)
            assert ok_a and ok_b
            dx, dy, _ = _best_shift(a, b)
            assert abs(dx) <= 1 and abs(dy) <= 1, (level.zoom, f.id, dx, dy)
            same = np.abs(a.astype(float) - b).mean()
            off = np.abs(np.roll(a.astype(float), 3, axis=1) - b).mean()
            assert same < 2.5 and off > 2 * same, (level.zoom, f.id, same, off)
    xy = np.concatenate([f.vertices[:, :2] for f in feats])
    c = (xy.min(axis=0) + xy.max(axis=0)) / 2
    window = CropWindow(float(c[0]), float(c[1]), 120.0)
    a, cov_a = crop(wf, window, crs, 128)
    b, cov_b = crop(xyz, window, crs, 128)
    assert cov_a == 1.0 and cov_b == 1.0
    assert len({t.path for t, _, _ in xyz.candidates(*window.grid(8), crs)}) >= 2
    dx, dy, err = _best_shift(a, b)
    assert abs(dx) <= 1 and abs(dy) <= 1 and err < 2.5, (dx, dy, err)


def test_transparent_pixels_are_no_coverage(tmp_path, osaka) -> None:
    """A pyramid tile's alpha-0 pixels count as not covered: a crop over a half-empty tile
    has half the coverage."""
    _, crs = osaka
    z, x, y = 19, 449240, 207680
    folder = tmp_path / str(z) / str(x)
    folder.mkdir(parents=True)
    rgba = np.zeros((256, 256, 4), np.uint8)
    rgba[:, :128] = (200, 10, 10, 255)  # west half red and opaque, east half transparent
    Image.fromarray(rgba, "RGBA").save(folder / f"{y}.png")
    src = XYZTiles(tmp_path)
    xmin, ymin, xmax, ymax = tile_bounds(z, x, y)
    window = CropWindow((xmin + xmax) / 2, (ymin + ymax) / 2, xmax - xmin)
    img, cov = crop(src, window, parse_crs(3857), 32)
    assert cov == pytest.approx(0.5, abs=0.04)
    assert (img[:, :14, 0] > 190).all()


def _p_flat(samples, images) -> dict[str, float]:
    """The roof model's p(flat) per sample building, with crops from ``images``."""
    stream = open_buildings([samples / SAMPLE])
    method = create(GenerateOptions(method="model", images=str(images)))
    out = {}
    for f in stream:
        ids = list(generation_targets(f))
        for oid, got in zip(ids, method.predictions([building_input(f, o) for o in ids],
                                                    stream.epsg), strict=True):
            assert isinstance(got, tuple), oid
            out[oid] = float(got[2]["kind"][0])
    return out


def test_generate_on_the_pyramid_gives_the_same_buildings(samples, pyramid, tmp_path) -> None:
    """``generate --images PYRAMID`` and ``--images data/samples/tiles`` (same seed) write the
    same buildings: same ids and methods, valid; the kind head's p(flat) within 0.2 of each
    other (the pyramid's crop is resampled twice, and a little softer: measured 0.03-0.14
    higher); and every building whose two calls fall on the same side of the model's
    ``flat_above`` gets the same roof type and polygon structure, every vertex at the same
    x, y, heights within 0.25 m (the model reads the ridge height off the image)."""
    outs, p_flat = [], []
    for images in (samples / "tiles", pyramid):
        out = tmp_path / f"{images.name}.city.json"
        res = CliRunner().invoke(main, ["generate", str(samples / SAMPLE), "--images",
                                        str(images), "--seed", "0", "-o", str(out)],
                                 catch_exceptions=False)
        assert res.exit_code == 0, res.output
        assert "had no image" not in res.output
        outs.append({f.id: f for f in open_buildings([out])})
        p_flat.append(_p_flat(samples, images))
    a, b = outs
    assert a.keys() == b.keys()
    flat_above = RoofChoice.of(json.loads((DEFAULT_ROOF_MODEL / "config.json").read_text())
                               ).flat_above
    assert flat_above is not None
    same_call = 0
    for oid, fa in a.items():
        oa, ob = fa.city_objects[oid]["attributes"], b[oid].city_objects[oid]["attributes"]
        assert oa["cw_method"] == ob["cw_method"] == "model"
        assert oa["cw_errors"] == ob["cw_errors"] == []
        pa, pb = p_flat[0][oid], p_flat[1][oid]
        assert abs(pa - pb) < 0.2, (oid, pa, pb)
        if (pa > flat_above) != (pb > flat_above):
            continue
        same_call += 1
        for key in ("cw_roof_type", "cw_roof_levels"):
            assert oa.get(key) == ob.get(key), (oid, key)
        assert fa.city_objects[oid]["geometry"] == b[oid].city_objects[oid]["geometry"], oid
        va, vb = fa.vertices, b[oid].vertices
        assert va.shape == vb.shape and np.allclose(va[:, :2], vb[:, :2], atol=1e-3)
        assert np.abs(va[:, 2] - vb[:, 2]).max() <= 0.25
    assert same_call >= 2


def test_tiles_to_xyz_command(samples, tmp_path) -> None:
    out = tmp_path / "xyz"
    res = CliRunner().invoke(main, ["tiles-to-xyz", str(samples / "tiles"), "-o", str(out),
                                    "--zoom", "16", "--min-zoom", "15"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "tiles-to-xyz:" in res.output and sorted(p.name for p in out.iterdir()) == ["15", "16"]
    assert not list(tmp_path.glob(".xyz.*"))
    again = CliRunner().invoke(main, ["tiles-to-xyz", str(samples / "tiles"), "-o", str(out)])
    assert again.exit_code == 2 and "not an empty folder" in again.output
    bad = CliRunner().invoke(main, ["tiles-to-xyz", str(tmp_path / "none"), "-o",
                                    str(tmp_path / "o2")])
    assert bad.exit_code == 2 and "none" in bad.output and not (tmp_path / "o2").exists()


def test_512_pixel_tiles_and_a_broken_tile(tmp_path, capsys) -> None:
    """Tiles of any size are placed by their zoom, x and y (here 512-pixel 'retina' tiles);
    an unreadable tile is warned about once and skipped, its neighbour still read."""
    z, y = 18, 103840
    for x, colour in ((224620, (10, 200, 10)), (224621, None)):
        folder = tmp_path / str(z) / str(x)
        folder.mkdir(parents=True)
        if colour is None:
            (folder / f"{y}.jpg").write_bytes(b"not a jpeg")
        else:
            Image.new("RGB", (512, 512), colour).save(folder / f"{y}.png")
    src = open_tiles(tmp_path)
    assert isinstance(src, XYZTiles) and len(src) == 2
    merc = parse_crs(3857)
    xmin, ymin, xmax, ymax = tile_bounds(z, 224620, y)
    span = xmax - xmin
    window = CropWindow(xmax, (ymin + ymax) / 2, span)  # half on each tile
    img, cov = crop(src, window, merc, 32)
    assert cov == pytest.approx(0.5, abs=0.04)
    assert (img[:, :14, 1] == 200).all()
    assert src.tile(224620, y).width == 512
    err = capsys.readouterr().err
    assert err.count("that tile is ignored") == 1 and "224621" in err
    crop(src, window, merc, 32)
    assert "ignored" not in capsys.readouterr().err  # said once


def test_zoom_needs_images(samples) -> None:
    for cmd in (["generate", str(samples / SAMPLE), "--method", "lod1"],
                ["dataset", str(samples / SAMPLE), "-o", "unused"]):
        res = CliRunner().invoke(main, [*cmd, "--zoom", "18"])
        assert res.exit_code == 2 and "--zoom is for an XYZ --images folder" in res.output


def test_real_kaga_photos_through_a_pyramid(corpus, tmp_path) -> None:
    """The corpus's real Kaga orthophotos (GeoTIFF, JGD2011 lon/lat) cut into XYZ tiles:
    the crops of their predicted footprints (given in EPSG:3857) from the pyramid match the
    crops from the GeoTIFFs within one pixel."""
    from pyogrio.raw import read as ogr_read

    folder = corpus / "imagery" / "kaga"
    if not folder.is_dir():
        pytest.skip("no corpus imagery")
    tifs = TileIndex(folder)
    s = write_pyramid(tifs, tmp_path / "xyz")
    assert s.zoom == 19  # 0.45 m Web Mercator pixels: z19's 0.30 m is the first as fine
    xyz = open_tiles(tmp_path / "xyz")
    merc = parse_crs(3857)
    import shapely

    checked = 0
    for gj in sorted(folder.glob("*.geojson")):
        meta, _, wkb, _ = ogr_read(str(gj))
        assert pyproj.CRS(meta["crs"]).to_epsg() == 3857
        for fp in [shapely.from_wkb(g) for g in wkb][:10]:
            a, ok_a = building_crop(tifs, fp, merc)
            b, ok_b = building_crop(xyz, fp, merc)
            if not (ok_a and ok_b):
                continue
            dx, dy, err = _best_shift(a, b, reach=2)
            assert abs(dx) <= 1 and abs(dy) <= 1 and err < 6, (gj.name, dx, dy, err)
            checked += 1
    assert checked >= 10
