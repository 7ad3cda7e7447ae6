"""render-ortho on real data: the roofs in the tiles are where the buildings are."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image, ImageDraw

from cityweaver.imagery.render import GREENNESS_THRESHOLD
from cityweaver.imagery.tiles import TileIndex

OSAKA = "plateau/27100_osaka-shi/52350302_bldg_6697_op.gml"


def _true_footprints(path, tile, index) -> np.ndarray:
    """The buildings' footprints drawn into the tile's pixel grid (independently of render)."""
    from cityweaver.geometry import footprint, mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    stream = open_buildings([path])
    mask = Image.new("1", (tile.width, tile.height), 0)
    draw = ImageDraw.Draw(mask)
    tr = None
    for feature in stream:
        mesh = mesh_from_feature(feature, min_lod=2) or mesh_from_feature(feature, min_lod=1)
        if mesh is None:
            continue
        if tr is None:
            from cityweaver.imagery.tiles import parse_crs

            tr = index.transformer(parse_crs(stream.epsg), tile.crs)
        fp = footprint(mesh)
        for poly in getattr(fp, "geoms", [fp]):
            for ring, value in [(poly.exterior, 1)] + [(r, 0) for r in poly.interiors]:
                x, y = np.asarray(ring.coords)[:, 0], np.asarray(ring.coords)[:, 1]
                lon, lat = tr.transform(x, y)
                col, row = tile.to_pixel(np.asarray(lon), np.asarray(lat))
                draw.polygon(list(zip(col + 0.5, row + 0.5, strict=True)), fill=value)
    return np.asarray(mask, dtype=bool)


def test_render_ortho_osaka_iou(corpus, tmp_path) -> None:
    from cityweaver.cli import main

    src = corpus / OSAKA
    r = CliRunner().invoke(main, ["render-ortho", str(src), "-o", str(tmp_path), "--gsd", "0.5"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "52350302.jpg").is_file() and (tmp_path / "52350302.jgw").is_file()
    index = TileIndex(tmp_path)
    assert all(t.how == "worldfile" and t.crs.to_epsg() == 6668 for t in index)
    tile = next(t for t in index if t.path.stem == "52350302")
    img = np.asarray(Image.open(tile.path).convert("RGB")).astype(np.float32)
    roofs = img[..., 1] - (img[..., 0] + img[..., 2]) / 2 < GREENNESS_THRESHOLD
    truth = _true_footprints(src, tile, index)
    iou = (roofs & truth).sum() / (roofs | truth).sum()
    print(f"Osaka 52350302: {truth.sum()} footprint pixels, IoU {iou:.3f}")
    assert truth.sum() > 10_000
    assert iou >= 0.9


def test_render_ortho_shading_tells_roof_shapes_apart(tmp_path) -> None:
    """Gable halves facing the sun and away from it differ; a flat roof is uniform."""
    from cityweaver.imagery.render import shade

    gable = np.array([[[0, 0, 5], [10, 0, 5], [10, 3, 7]], [[0, 6, 5], [10, 3, 7], [10, 6, 5]]],
                     float)
    vis, rgb = shade(gable, "b1")
    assert vis.all() and abs(rgb[0].mean() - rgb[1].mean()) > 20  # south half is lit
    flat = np.array([[[0, 0, 5], [10, 0, 5], [10, 6, 5]], [[0, 0, 5], [10, 6, 5], [0, 6, 5]]],
                    float)
    vis, rgb = shade(flat, "b1")
    assert np.allclose(rgb[0], rgb[1])
    wall = np.array([[[0, 0, 0], [10, 0, 0], [10, 0, 5]]], float)
    assert not shade(wall, "b1")[0].any()


def test_render_ortho_errors(tmp_path) -> None:
    from cityweaver.cli import main

    r = CliRunner().invoke(main, ["render-ortho", str(tmp_path / "nope.gml"), "-o",
                                  str(tmp_path / "t")])
    assert r.exit_code == 2 and "nope.gml" in r.output
    r = CliRunner().invoke(main, ["render-ortho", str(tmp_path), "-o", str(tmp_path / "t"),
                                  "--gsd", "-1"])
    assert r.exit_code == 2


@pytest.mark.parametrize("fmt", ["png"])
def test_render_ortho_png_rotterdam_without_crs(corpus, tmp_path, fmt) -> None:
    """A file without a CRS still renders: grid tiles, a world file, no .prj."""
    from cityweaver.imagery.render import render_ortho

    s = render_ortho([corpus / "cityjson/rotterdam/rotterdam_subset.json"], tmp_path, gsd=1.0,
                     fmt=fmt)
    assert s.tiles
    assert all(p.suffix == ".png" and p.stem.startswith("tile_local_E") for p in s.tiles)
    assert all(p.with_suffix(".pgw").is_file() and not p.with_suffix(".prj").exists()
               for p in s.tiles)
    index = TileIndex(tmp_path)
    assert len(index) == len(s.tiles) and all(t.crs is None for t in index)


def test_tiles_of_two_crss_do_not_collide(corpus, tmp_path) -> None:
    """Delfshaven (EPSG:28992) and the Rotterdam subset (no CRS) cover the same square
    kilometres: each keeps its own tiles."""
    from cityweaver.imagery.render import render_ortho

    s = render_ortho([corpus / "cityjson/rotterdam/rotterdam_subset.json",
                      corpus / "cityjson/rotterdam/3-20-DELFSHAVEN.city.json"], tmp_path, gsd=2.0)
    names = [p.stem for p in s.tiles]
    assert len(set(names)) == len(names)
    assert any(n.startswith("tile_local_") for n in names)
    assert any(n.startswith("tile_EPSG28992_") for n in names)
