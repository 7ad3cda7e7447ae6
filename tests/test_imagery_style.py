"""Styles of the stand-in orthophotos: the default look is unchanged, the others vary it."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cityweaver.imagery.crop import CropWindow
from cityweaver.imagery.render import collect_scenes, render_ortho
from cityweaver.imagery.style import FAMILIES, Style, cast_shadows, random_style
from cityweaver.imagery.window import SceneIndex, render_window


def test_default_style_reproduces_the_sample_tiles(samples, tmp_path):
    """data/samples/tiles/ were rendered before styles existed: the default style gives the
    same bytes (the README's command)."""
    render_ortho([samples / "osaka_51357382.city.json"], tmp_path, gsd=0.5)
    for tile in sorted((samples / "tiles").glob("*.jpg")):
        assert (tmp_path / tile.name).read_bytes() == tile.read_bytes(), tile.name


def test_train_and_unseen_styles_differ_from_default_and_each_other(samples, tmp_path):
    out = {}
    for family in FAMILIES:
        folder = tmp_path / family
        render_ortho([samples / "osaka_51357382.city.json"], folder, gsd=0.5, style=family,
                     seed=3)
        out[family] = np.asarray(Image.open(next(folder.glob("*.jpg"))), dtype=np.float64)
    for a, b in (("default", "train"), ("default", "unseen"), ("train", "unseen")):
        assert np.abs(out[a] - out[b]).mean() > 3.0, (a, b)


def test_random_styles_stay_in_their_family():
    rng = np.random.default_rng(0)
    train = [random_style(rng, "train") for _ in range(200)]
    assert all(60 <= s.sun_azimuth <= 240 and 30 <= s.sun_elevation <= 70 for s in train)
    unseen = random_style(rng, "unseen")
    assert not 60 <= unseen.sun_azimuth <= 240 and unseen.sun_elevation < 30
    with pytest.raises(ValueError):
        random_style(rng, "sepia")


def test_shadows_fall_away_from_the_sun():
    """A 10 m tower on flat ground: shadowed pixels lie on the side away from the sun."""
    h = np.zeros((60, 60))
    h[25:35, 25:35] = 10.0
    for az in (90.0, 180.0, 270.0):
        s = Style("train", sun_azimuth=az, sun_elevation=45.0, shadows=0.5)
        shadow = cast_shadows(h, 0.5, s)
        rows, cols = np.nonzero(shadow & (h == 0))
        assert len(rows) > 20
        d = np.array([np.sin(np.radians(az)), -np.cos(np.radians(az))])  # towards the sun
        rel = np.stack([cols - 29.5, rows - 29.5], axis=1)
        assert np.all(rel @ d < 0)


def test_a_rendered_crop_shows_the_building_where_it_is(samples):
    """The crop renderer (what the roof dataset trains on) puts the roof inside the
    footprint: the roof pixels differ from the ground outside it."""
    from cityweaver.geometry import footprint, mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    scene = collect_scenes([samples / "osaka_51357382.city.json"])[0]
    index = SceneIndex.of(scene)
    feature = next(iter(open_buildings([samples / "osaka_51357382.city.json"])))
    fp = footprint(mesh_from_feature(feature, min_lod=2))
    win = CropWindow.around(fp.bounds, 0.3)
    img = render_window(index, win, 32, Style(), 0, "t")
    import shapely

    x, y = win.grid(32)
    inside = shapely.contains_xy(fp.buffer(-0.5), x, y)
    outside = ~shapely.contains_xy(fp.buffer(1.0), x, y)
    green = img[..., 1].astype(float) - (img[..., 0].astype(float) + img[..., 2]) / 2
    assert green[outside].mean() > green[inside].mean() + 5
