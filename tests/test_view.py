"""``cityweaver view``: the page is built from the samples and checked in a real headless
Chromium (Debian's package; the browser tests skip only where no chromium is installed):
no console error, a canvas that is not blank, the legend's colours among its pixels, and a
click on a known building showing that building's id."""

from __future__ import annotations

import base64
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from cityweaver.cli import main
from cityweaver.io.inputs import open_buildings
from cityweaver.view import payload
from cityweaver.view.browser import Browser, find_chromium
from cityweaver.view.page import ViewOptions, build_page, write_page
from cityweaver.view.scene import build_layer, make_chunks, scene_origin

SAMPLES = Path(__file__).resolve().parent.parent / "data" / "samples"
OSAKA = SAMPLES / "osaka_51357382.city.json"
needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="no chromium installed")


def run(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.output  # stdout and stderr, as a terminal shows them


@pytest.fixture(scope="module")
def checked(tmp_path_factory) -> Path:
    """The Osaka sample validated (cw_bmqi, cw_errors) and its report."""
    d = tmp_path_factory.mktemp("view")
    code, out = run("validate", OSAKA, "-o", d / "osaka.checked.city.json", "--report",
                    d / "report.json", "--fail-on", "never", "-q")
    assert code == 0, out
    return d / "osaka.checked.city.json"


@pytest.fixture(scope="module")
def spread(checked: Path) -> Path:
    """The validated sample with its four BMQI values moved into four legend classes, so that
    four colours must show."""
    doc = json.loads(checked.read_text(encoding="utf-8"))
    for obj, v in zip(doc["CityObjects"].values(), (0.3, 0.75, 0.93, 0.99), strict=True):
        obj["attributes"]["cw_bmqi"] = v
    out = checked.with_name("osaka.spread.city.json")
    out.write_text(json.dumps(doc), encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def browser():
    if find_chromium() is None:
        pytest.skip("no chromium installed")
    with Browser(900, 640, timeout=60) as b:
        yield b


def page_data(html: Path) -> tuple[dict, bytes]:
    text = html.read_text(encoding="utf-8")
    m = re.search(r'<script type="application/octet-stream" id="cw-data">([^<]*)</script>', text)
    assert m is not None
    return payload.decode(m.group(1))


def canvas_pixels(b: Browser) -> np.ndarray:
    """The WebGL canvas alone (no legend or panel over it), (h, w, 3) uint8."""
    url = b.evaluate("window.cwView.canvasPNG()")
    img = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")
    return np.asarray(img)


def has_colour(pixels: np.ndarray, hex_colour: str, tol: int = 8) -> int:
    """How many pixels are within ``tol`` (per channel) of the colour."""
    c = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(pixels.astype(int) - c).max(axis=2) <= tol).sum())


def open_page(b: Browser, html: Path) -> None:
    """Load the page from disk; it must ask nothing of a network (file: itself, data: and
    blob: URLs are all it may load)."""
    b.errors.clear()
    b.requests.clear()
    b.open(html)
    assert b.evaluate("window.cwView.error") is None
    b.evaluate("new Promise(r => requestAnimationFrame(() => r(1)))")
    assert b.requests and all(u.startswith(("file:", "data:", "blob:")) for u in b.requests), \
        b.requests


# --- the page's data, without a browser -----------------------------------------------------
def test_page_is_self_contained_and_holds_every_triangle(checked: Path, tmp_path: Path) -> None:
    out = tmp_path / "view.html"
    code, text = run("view", checked, "-o", out)
    assert code == 0, text
    assert "4 buildings" in text and "written to" in text
    html = out.read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)=["']?(https?:|//)""", html)  # nothing from a network
    assert "three.js authors" in html.lower() or "@license" in html  # the vendored licence kept
    header, block = page_data(out)
    (layer,) = header["layers"]
    assert [b["id"] for b in layer["buildings"]] and len(layer["buildings"]) == 4
    tris = sum(payload.array(block, c["indices"]).size // 3 for c in layer["chunks"])
    doc = json.loads(checked.read_text(encoding="utf-8"))
    assert tris == int(text.split("(")[1].split(" triangles")[0])
    assert {b["id"] for b in layer["buildings"]} == set(doc["CityObjects"])
    for b in layer["buildings"]:
        assert b["findings"] == []  # every sample building is valid
        assert b["attributes"]["cw_bmqi"] == doc["CityObjects"][b["id"]]["attributes"]["cw_bmqi"]
    assert layer["schemes"]["cw_bmqi"]["legend"][5]["count"] == 4  # all four ≥ 0.95


def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path: Path) -> None:
    bad = tmp_path / "bad.city.json"
    bad.write_text("{not json", encoding="utf-8")
    out = tmp_path / "view.html"
    code, text = run("view", bad, "-o", out)
    assert code == 2 and "bad.city.json" in text and len(text.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".view.html.*"))
    code, text = run("view", OSAKA, "--report", bad, "-o", out)
    assert code == 2 and "bad.city.json" in text and not out.exists()
    code, text = run("view", OSAKA, "--images", tmp_path / "no_tiles", "-o", out)
    assert code == 2 and "no_tiles" in text and not out.exists()
    code, text = run("view", OSAKA, "--report", OSAKA, "-o", out)  # JSON, but not a report
    assert code == 2 and "neither a validate report" in text and not out.exists()


def test_help_has_examples() -> None:
    code, text = run("view", "--help")
    assert code == 0 and "Examples:" in text and "--compare" in text


# --- in Chromium --------------------------------------------------------------------------
@needs_chromium
def test_page_in_chromium(browser: Browser, spread: Path, tmp_path: Path) -> None:
    out = tmp_path / "view.html"
    assert run("view", spread, "-o", out, "-q")[0] == 0
    open_page(browser, out)
    png = browser.screenshot()
    assert png.startswith(b"\x89PNG")
    assert browser.errors == []
    pixels = canvas_pixels(browser)
    background = np.array([0xF4, 0xF4, 0xF0])
    assert (np.abs(pixels.astype(int) - background).max(axis=2) > 10).mean() > 0.2
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50  # shaded, not one flat fill
    legend = browser.evaluate("window.cwView.legendColors()")
    assert len(legend) == 4  # the four classes the buildings fall in
    for colour in legend:
        assert has_colour(pixels, colour) >= 3, colour
    # a click on a legend entry fades the other classes away, a second click brings them back
    row = f"document.querySelector('#cw-legend .cw-row[data-color=\"{legend[0]}\"]')"
    browser.evaluate(f"{row}.click(); window.cwView.renderNow(); 1")
    faded = canvas_pixels(browser)
    assert has_colour(faded, legend[0]) >= 3
    assert all(has_colour(faded, c) == 0 for c in legend[1:])
    browser.evaluate(f"{row}.click(); window.cwView.renderNow(); 1")
    assert all(has_colour(canvas_pixels(browser), c) >= 3 for c in legend)
    # a scripted click on a known building shows its id
    for bid in browser.evaluate("window.cwView.ids()"):
        pos = browser.evaluate(f"window.cwView.screenPositionOf({json.dumps(bid)})")
        assert pos is not None
        if browser.evaluate(f"window.cwView.pickAt({pos['x']}, {pos['y']})") != bid:
            continue  # hidden behind another building from this view
        browser.click(pos["x"], pos["y"])
        shown = browser.evaluate("document.getElementById('cw-panel').innerText")
        assert bid in shown and "valid: no findings" in shown
        break
    else:
        pytest.fail("no building could be clicked")
    browser.click(5, 320)  # the empty ground: the panel closes
    assert browser.evaluate("window.cwView.selectedId()") is None
    # the find box selects a building by id
    last = browser.evaluate("window.cwView.ids()")[-1]
    browser.evaluate(f"document.getElementById('cw-find-id').value = {json.dumps(last)};"
                     "document.getElementById('cw-find').requestSubmit(); 1")
    assert browser.evaluate("window.cwView.selectedId()") == last
    assert last in browser.evaluate("document.getElementById('cw-panel').innerText")
    browser.evaluate("document.getElementById('cw-find-id').value = 'nope';"
                     "document.getElementById('cw-find').requestSubmit(); 1")
    assert browser.evaluate("document.getElementById('cw-find-msg').textContent") == "no such id"
    assert browser.errors == []


@needs_chromium
def test_compare_toggles_and_side_by_side(browser: Browser, checked: Path, tmp_path: Path
                                          ) -> None:
    out = tmp_path / "compare.html"
    report = checked.with_name("report.json")
    assert run("view", checked, "--compare", OSAKA, "--report", report, "-o", out,
               "--color-by", "errors", "-q")[0] == 0
    open_page(browser, out)
    modes = browser.evaluate("[...document.querySelectorAll('#cw-modes button')]"
                             ".map(b => b.textContent)")
    assert modes == ["generated", "ground truth", "side by side"]
    gt = browser.evaluate("window.cwView.ids('ground truth')")
    assert sorted(gt) == sorted(browser.evaluate("window.cwView.ids('generated')"))
    assert browser.evaluate(f"window.cwView.screenPositionOf({json.dumps(gt[0])}, "
                            "'ground truth')") is None  # hidden until asked for
    browser.evaluate("window.cwView.setMode('side by side'); window.cwView.renderNow(); 1")
    # the generated layer is coloured "valid"; the ground truth was never validated
    pixels = canvas_pixels(browser)
    assert has_colour(pixels, "#1a9850") >= 3 and has_colour(pixels, "#b4b4b4") >= 3
    clicked = None
    for bid in gt:
        pos = browser.evaluate(f"window.cwView.screenPositionOf({json.dumps(bid)}, "
                               "'ground truth')")
        if pos and browser.evaluate(f"window.cwView.pickAt({pos['x']}, {pos['y']})") == bid:
            browser.click(pos["x"], pos["y"])
            clicked = bid
            break
    assert clicked is not None
    panel = browser.evaluate("document.getElementById('cw-panel').innerText")
    assert clicked in panel and "ground truth" in panel and "not validated" in panel
    # the menu recolours: the legend follows
    browser.evaluate("const s = document.getElementById('cw-color'); s.value = 'cw_bmqi';"
                     "s.dispatchEvent(new Event('change')); 1")
    assert browser.evaluate("document.querySelector('#cw-legend h2').textContent") == "BMQI"
    assert browser.errors == []


@needs_chromium
def test_ground_image_from_tiles(browser: Browser, checked: Path, tmp_path: Path) -> None:
    out = tmp_path / "ortho.html"
    code, text = run("view", checked, "--images", SAMPLES / "tiles", "-o", out)
    assert code == 0 and "ground image 100% covered" in text, text
    assert page_data(out)[0]["ground"]["side"] > 0
    open_page(browser, out)
    pixels = canvas_pixels(browser)
    plain = np.array([0xDC, 0xDC, 0xD2])
    # the stand-in ortho is shaded roofs on a green-grey ground, not the plain ground colour
    assert (np.abs(pixels.astype(int) - plain).max(axis=2) <= 2).mean() < 0.05
    assert browser.errors == []


def test_rmse_from_an_evaluate_report_colours_both_layers(tmp_path: Path) -> None:
    gen, ev, out = tmp_path / "lod1.city.json", tmp_path / "eval.json", tmp_path / "v.html"
    assert run("generate", OSAKA, "--method", "lod1", "-o", gen, "-q")[0] == 0
    assert run("evaluate", gen, OSAKA, "--json", ev)[0] == 0
    code, text = run("view", gen, "--compare", OSAKA, "--report", ev, "--color-by", "rmse",
                     "-o", out)
    assert code == 0 and "4 generated buildings" in text and "4 ground truth buildings" in text
    header, _ = page_data(out)
    assert header["colorBy"] == "rmse"
    method = header["layers"][0]["schemes"]["cw_method"]["legend"]
    assert [(e["label"], e["count"]) for e in method] == [("lod1", 4), ("no value", 0)]
    rows = {r["id"]: r["rmse"] for r in json.loads(ev.read_text())["buildings"]}
    for layer in header["layers"]:
        scheme = layer["schemes"]["rmse"]
        for b, cls in zip(layer["buildings"], scheme["classes"], strict=True):
            assert b["evaluation"]["rmse"] == rows[b["id"]]
            # the class is the one whose bounds hold the value
            label = scheme["legend"][cls]["label"]
            assert label == "< 0.25" if rows[b["id"]] < 0.25 else label != "no value"


def _raised_roof_corner(checked: Path, out: Path) -> str:
    """The validated sample with the highest vertex of its first building raised 0.5 m: its
    roof and walls are no longer planar (a real finding for the validator)."""
    doc = json.loads(checked.read_text(encoding="utf-8"))
    bid = next(iter(doc["CityObjects"]))
    geom = doc["CityObjects"][bid]["geometry"][0]
    used = {v for shell in geom["boundaries"] for surface in shell for ring in surface
            for v in ring} if geom["type"] == "Solid" else set()
    top = max(used, key=lambda v: doc["vertices"][v][2])
    doc["vertices"][top][2] += round(0.5 / doc["transform"]["scale"][2])
    out.write_text(json.dumps(doc), encoding="utf-8")
    return bid


@needs_chromium
def test_findings_of_an_invalid_building_in_the_panel(browser: Browser, checked: Path,
                                                      tmp_path: Path) -> None:
    broken, report, out = (tmp_path / "broken.city.json", tmp_path / "r.json",
                           tmp_path / "findings.html")
    bid = _raised_roof_corner(checked, broken)
    assert run("validate", broken, "--report", report, "-q")[0] == 1
    codes = sorted({e["code"] for f in json.loads(report.read_text())["features"]
                    if f["id"] == bid for e in f["errors"]})
    assert codes
    assert run("view", broken, "--report", report, "--color-by", "errors", "-o", out,
               "-q")[0] == 0
    open_page(browser, out)
    assert browser.evaluate(f"window.cwView.focus({json.dumps(bid)}, null, 4)")
    browser.evaluate("window.cwView.renderNow(); 1")
    pos = browser.evaluate(f"window.cwView.screenPositionOf({json.dumps(bid)})")
    assert browser.evaluate(f"window.cwView.pickAt({pos['x']}, {pos['y']})") == bid
    browser.click(pos["x"], pos["y"])
    panel = browser.evaluate("document.getElementById('cw-panel').innerText")
    assert bid in panel
    for code in codes:
        assert str(code) in panel
    legend = browser.evaluate("[...document.querySelectorAll('#cw-legend .cw-row')]"
                              ".map(r => r.innerText)")
    assert any(" ".join(map(str, codes)) in row for row in legend)
    assert browser.errors == []


def test_geographic_input_is_shown_in_metres(tmp_path: Path) -> None:
    """PLATEAU kept in EPSG:6697 (x = lon, y = lat in degrees) looks like its projected
    import: the page's extent in metres agrees within 1 %."""
    gml = SAMPLES / "51357382_bldg_6697_op.gml"
    keep, kept_page, page = tmp_path / "keep.city.json", tmp_path / "k.html", tmp_path / "p.html"
    assert run("import", gml, "--crs", "keep", "-o", keep, "-q")[0] == 0
    assert run("view", keep, "-o", kept_page, "-q")[0] == 0
    assert run("view", OSAKA, "-o", page, "-q")[0] == 0
    geo, proj = (np.array(page_data(p)[0]["layers"][0]["bbox"]) for p in (kept_page, page))
    assert page_data(kept_page)[0]["epsg"] == 6697
    size_geo, size_proj = geo[3:] - geo[:3], proj[3:] - proj[:3]
    assert np.allclose(size_geo, size_proj, rtol=0.01), (size_geo, size_proj)


def test_compare_in_another_crs_is_refused(tmp_path: Path) -> None:
    keep, out = tmp_path / "keep.city.json", tmp_path / "v.html"
    assert run("import", SAMPLES / "51357382_bldg_6697_op.gml", "--crs", "keep", "-o", keep,
               "-q")[0] == 0
    code, text = run("view", OSAKA, "--compare", keep, "-o", out)
    assert code == 2 and "EPSG:6697" in text and "keep.city.json" in text and not out.exists()


def test_the_input_is_never_the_output(tmp_path: Path) -> None:
    src = tmp_path / "osaka.city.json"
    src.write_bytes(OSAKA.read_bytes())
    for args in (["view", src, "-o", src], ["view", OSAKA, "--compare", src, "-o", src]):
        code, text = run(*args)
        assert code == 2 and "is the input file" in text
        assert src.read_bytes() == OSAKA.read_bytes()


@pytest.mark.parametrize("damage", ["minus_one", "too_big", "too_deep"])
def test_bad_vertex_indices_are_one_line_errors(tmp_path: Path, damage: str) -> None:
    doc = json.loads(OSAKA.read_text(encoding="utf-8"))
    oid = next(iter(doc["CityObjects"]))
    geom = doc["CityObjects"][oid]["geometry"][-1]
    ring = geom["boundaries"][0][0][0]
    if damage == "minus_one":
        ring[0] = -1
    elif damage == "too_big":
        ring[0] = len(doc["vertices"]) + 10**12
    else:
        geom["boundaries"] = [geom["boundaries"]]
    src, out = tmp_path / "bad.city.json", tmp_path / "v.html"
    src.write_text(json.dumps(doc), encoding="utf-8")
    code, text = run("view", src, "-o", out)
    assert code == 2 and "bad.city.json" in text and oid in text, text
    assert len(text.strip().splitlines()) == 1 and not out.exists()


def test_chunks_hold_each_building_once_and_exactly(checked: Path) -> None:
    """Merged meshes give back every building's own triangles, whatever the chunk size."""
    layer, _, skipped = build_layer("b", open_buildings([checked]))
    assert skipped == 0
    origin = scene_origin([layer])
    for limit in (65535, 40, 1):
        chunks = make_chunks(layer.buildings, origin, limit)
        assert [c.b0 for c in chunks] == sorted({c.b0 for c in chunks})
        assert chunks[0].b0 == 0 and chunks[-1].b1 == len(layer.buildings)
        for c in chunks:
            for j, k in enumerate(range(c.b0, c.b1)):
                b = layer.buildings[k]
                tri = c.indices[c.first_index[j]:c.first_index[j + 1]].reshape(-1, 3)
                got = c.positions[tri.astype(np.int64)]
                want = (b.vertices[b.faces] - origin).astype(np.float32)
                assert np.array_equal(got, want)
        if limit == 1:
            assert len(chunks) == len(layer.buildings)  # a building is never split


@needs_chromium
def test_picking_across_many_meshes(browser: Browser, checked: Path, tmp_path: Path) -> None:
    """One mesh per building (chunks of 1 vertex): a click still names the building under
    the mouse, and every building keeps its colour."""
    out = tmp_path / "many.html"
    html, summary = build_page([str(checked)], ViewOptions(color_by="errors", chunk_vertices=1))
    write_page(html, out)
    assert summary.chunks == 4
    open_page(browser, out)
    assert browser.evaluate("window.cwView.stats.meshes") == 4
    picked = set()
    for bid in browser.evaluate("window.cwView.ids()"):
        assert browser.evaluate(f"window.cwView.focus({json.dumps(bid)}, null, 4)")
        pos = browser.evaluate(f"window.cwView.screenPositionOf({json.dumps(bid)})")
        browser.click(pos["x"], pos["y"])
        if browser.evaluate("window.cwView.selectedId()") == bid:
            picked.add(bid)
    assert len(picked) == 4
    assert has_colour(canvas_pixels(browser), "#1a9850") >= 3
    assert browser.errors == []


def test_citygml_in_and_the_page_on_stdout() -> None:
    """CityGML is imported on the fly; without -o the page goes to stdout, the summary to
    stderr."""
    r = CliRunner().invoke(main, ["view", str(SAMPLES / "51357382_bldg_6697_op.gml")])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("<!DOCTYPE html>") and r.stdout.rstrip().endswith("</html>")
    assert "written to stdout" in r.stderr and "written to" not in r.stdout
    header = payload.decode(re.search(r'id="cw-data">([^<]*)<', r.stdout).group(1))[0]
    assert header["epsg"] == 10167 and len(header["layers"][0]["buildings"]) == 4
