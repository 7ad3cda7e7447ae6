"""Bad CityGML input: one clear line naming the file (and line), exit 2, no output file."""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from cityweaver.cli import main
from cityweaver.io.cityjson.schema import validate_file


def run(tmp_path: Path, *inputs: str) -> tuple[int, str, Path]:
    out = tmp_path / "out.city.json"
    res = CliRunner().invoke(main, ["import", *inputs, "-o", str(out)])
    return res.exit_code, res.stderr, out


def assert_error(code: int, stderr: str, out: Path, *needles: str) -> None:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, stderr
    assert len(lines) == 1 and lines[0].startswith("cityweaver: error: ")
    for n in needles:
        assert n in lines[0]
    assert not out.exists()
    assert not list(out.parent.glob(".out.city.json.*"))  # no temp file left behind


def test_malformed_xml_names_file_and_line(corpus: Path, tmp_path: Path) -> None:
    f = corpus / "invalid/libplateau/53392642_bldg_6697_op2.gml"
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, f"{f}:538:", "malformed XML", "energy")


def test_citygml3_is_refused(corpus: Path, tmp_path: Path) -> None:
    f = corpus / "plateau/13104_shinjuku-ku/citygml3/53394517_bldg_6697_op.gml"
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, str(f), "CityGML 3.0")


def test_wrong_srs_name(corpus: Path, tmp_path: Path) -> None:
    f = corpus / "invalid/plateau-builder/C01_C04_L05_L06_L07_L11_L13_T03_invalid_demo.gml"
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, f"{f}:", "EPSG/0/669", "--crs-override")


def test_crs_override_proceeds(corpus: Path, tmp_path: Path) -> None:
    f = corpus / "invalid/plateau-builder/C01_C04_L05_L06_L07_L11_L13_T03_invalid_demo.gml"
    out = tmp_path / "o.city.json"
    res = CliRunner().invoke(main, ["import", str(f), "--crs-override", "EPSG:6697",
                                    "-o", str(out)])
    assert res.exit_code == 0, res.stderr
    # 2 buildings: the third <bldg:Building> of the file is inside an XML comment
    assert "buildings 2" in res.stderr and "EPSG:10170" in res.stderr
    assert validate_file(out) == []


def test_empty_file(tmp_path: Path) -> None:
    f = tmp_path / "empty.gml"
    f.write_bytes(b"")
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, str(f), "empty file")


def test_no_such_file(tmp_path: Path) -> None:
    code, err, out = run(tmp_path, str(tmp_path / "missing.gml"))
    assert_error(code, err, out, "missing.gml", "no such file")


def test_no_buildings_is_a_warning(corpus: Path, tmp_path: Path) -> None:
    f = corpus / "invalid/val3dity/gml/csol1.gml"
    code, err, out = run(tmp_path, str(f))
    assert code == 0
    assert "warning: no buildings found" in err
    assert validate_file(out) == []


XXE = b"""<?xml version="1.0"?>
<!DOCTYPE core:CityModel [ <!ENTITY xxe SYSTEM "file:///etc/passwd"> ]>
<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0"
  xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:gml="http://www.opengis.net/gml">
<core:cityObjectMember><bldg:Building gml:id="b1"><gml:name>&xxe;</gml:name></bldg:Building>
</core:cityObjectMember></core:CityModel>
"""
BOMB = b"""<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>
<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0">&lol3;</core:CityModel>
"""


@pytest.mark.parametrize("payload", [XXE, BOMB], ids=["external-entity", "entity-expansion"])
def test_entities_are_refused(tmp_path: Path, payload: bytes) -> None:
    f = tmp_path / "evil.gml"
    f.write_bytes(payload)
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, f"{f}:2:", "refused")
    assert "root:" not in err


def test_zip_without_citygml(tmp_path: Path) -> None:
    z = tmp_path / "nothing.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("README.txt", "no city here")
    code, err, out = run(tmp_path, str(z))
    assert_error(code, err, out, str(z), "no CityGML")


def test_not_a_zip(tmp_path: Path) -> None:
    z = tmp_path / "broken.zip"
    z.write_bytes(b"PK\x03\x04 not really")
    code, err, out = run(tmp_path, str(z))
    assert_error(code, err, out, str(z), "zip")


def test_not_citygml(tmp_path: Path) -> None:
    f = tmp_path / "other.gml"
    f.write_text('<?xml version="1.0"?><kml xmlns="http://www.opengis.net/kml/2.2"/>')
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, str(f), "not CityGML")


@pytest.mark.parametrize("case, problem", [
    ("L07_LOD2-4/l7_fail_lod2.gml", "duplicate points 1"),
    ("L14/input.gml", "open shells 1"),
])
def test_geometry_errors_are_imported_and_counted(corpus: Path, tmp_path: Path, case: str,
                                                  problem: str) -> None:
    f = corpus / "invalid/plateau-qc" / case
    code, err, out = run(tmp_path, str(f))
    assert code == 0
    assert problem in err and "kept as they are" in err
    assert validate_file(out) == []


BAD_NUMBER = """<?xml version="1.0"?>
<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0"
 xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:gml="http://www.opengis.net/gml">
<gml:boundedBy><gml:Envelope srsName="EPSG:6697"><gml:lowerCorner>35 139 0</gml:lowerCorner>
<gml:upperCorner>35 139 0</gml:upperCorner></gml:Envelope></gml:boundedBy>
<core:cityObjectMember><bldg:Building gml:id="b1"><bldg:lod1Solid><gml:Solid><gml:exterior>
<gml:CompositeSurface><gml:surfaceMember><gml:Polygon><gml:exterior><gml:LinearRing>
<gml:posList>35 139 0 35.1 139 0 35.1 {x} 0 35 139 0</gml:posList></gml:LinearRing></gml:exterior>
</gml:Polygon></gml:surfaceMember></gml:CompositeSurface></gml:exterior></gml:Solid>
</bldg:lod1Solid></bldg:Building></core:cityObjectMember>
</core:CityModel>
"""


@pytest.mark.parametrize("x, needle", [("abc", ":8: bad number in <posList>"),
                                       ("", "not a list of 3D points")])
def test_bad_coordinates(tmp_path: Path, x: str, needle: str) -> None:
    f = tmp_path / "bad.gml"
    f.write_text(BAD_NUMBER.format(x=x), encoding="utf-8")
    code, err, out = run(tmp_path, str(f))
    assert_error(code, err, out, str(f), needle)


def test_folder_walk_skips_non_citygml2_files_with_a_warning(corpus: Path, tmp_path: Path) -> None:
    """A folder holding a CityGML 3.0 copy next to the 2.0 file: the 3.0 one is skipped."""
    folder = corpus / "plateau/13104_shinjuku-ku"
    out = tmp_path / "out.city.json"
    res = CliRunner().invoke(main, ["import", str(folder), "-o", str(out)])
    assert res.exit_code == 0, res.stderr
    assert "warning: skipped" in res.stderr and "CityGML 3.0" in res.stderr
    assert "buildings 2" in res.stderr  # the two CityGML 2.0 files of the folder
    assert validate_file(out) == []


def test_untransformable_coordinates(tmp_path: Path) -> None:
    """Points pyproj cannot carry into the target CRS (inf) are an error, not a broken file."""
    f = tmp_path / "far.gml"
    text = BAD_NUMBER.format(x="139").replace("EPSG:6697", "EPSG:25832")
    f.write_text(text.replace("35 139 0", "1e9 5e9 0").replace("35.1 139 0", "1.1e9 5e9 0")
                 .replace("35.1 139 0", "1.1e9 5.1e9 0"), encoding="utf-8")
    code, err, out = run(tmp_path, str(f), "--crs", "EPSG:6677")
    assert_error(code, err, out, str(f), "cannot be transformed from EPSG:25832 to EPSG:6677")


SAMPLE_GML = Path(__file__).resolve().parent.parent / "data/samples/51357382_bldg_6697_op.gml"


@pytest.mark.parametrize("token", ["NaN", "inf", "-Infinity"])
@pytest.mark.parametrize("zipped", [False, True])
def test_a_non_finite_coordinate_names_its_line(tmp_path: Path, token: str,
                                                zipped: bool) -> None:
    """Issue 18: NaN in a posList was refused naming the file but not the line."""
    gml = SAMPLE_GML.read_text(encoding="utf-8")
    at = gml.index("<gml:posList>", gml.index("lod2")) + len("<gml:posList>")
    line = gml.count("\n", 0, at) + 1
    bad = gml[:at] + token + gml[gml.index(" ", at):]
    src = tmp_path / "bad.gml"
    src.write_text(bad, encoding="utf-8")
    name = f"{src}:{line}:"
    if zipped:
        with zipfile.ZipFile(tmp_path / "bad.zip", "w") as zf:
            zf.write(src, "udx/bldg/bad.gml")
        src = tmp_path / "bad.zip"
        name = f"{src}!udx/bldg/bad.gml:{line}:"
    code, err, out = run(tmp_path, str(src))
    assert_error(code, err, out, name, "not finite")
