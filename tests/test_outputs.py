"""Issue 18: no output target can lose data — devices, FIFOs, symlinks, the input itself, a
full disk, SIGTERM. Each case runs the command line as a user would (a subprocess), and checks
the exit code, the one-line message naming the path given, and what is left on disk."""

from __future__ import annotations

import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cityweaver.io.cityjson.schema import validate_file

GML = "51357382_bldg_6697_op.gml"
CITYJSON = "osaka_51357382.city.json"


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cityweaver", *args], capture_output=True,
                          text=True, check=False, **kw)


def _one_error_line(res: subprocess.CompletedProcess, *names: str) -> str:
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("cityweaver: error:") and all(n in lines[0] for n in names)
    return lines[0]


def _no_part_files(folder: Path) -> None:
    assert not [p.name for p in folder.rglob("*.part")]


def test_output_into_a_fifo_is_written_through_and_the_fifo_kept(samples, tmp_path):
    """Renaming a temp file over a FIFO would replace the node: it is written in place."""
    import threading

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    res = _cli("import", str(samples / GML), "-o", str(fifo), "-q")
    reader.join(30)
    assert res.returncode == 0, res.stderr
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    out = tmp_path / "out.city.json"
    out.write_bytes(got[0])
    assert validate_file(out) == []
    _no_part_files(tmp_path)


@pytest.mark.parametrize("command", ["import", "validate", "generate", "export"])
def test_output_to_dev_null_works_and_dev_full_fails_in_one_line(samples, command):
    """Character devices are written directly: -o /dev/null is the usual way to run for the
    summary alone, and /dev/full (as root) stays a device after its ENOSPC (export: GDAL
    writes a temp file by name, which is then copied into the device, not renamed over it)."""
    src = samples / (GML if command == "import" else CITYJSON)
    extra = {"generate": ["--method", "lod1"], "export": ["--format", "gpkg"]}.get(command, [])
    res = _cli(command, str(src), *extra, "-o", "/dev/null", "-q")
    assert res.returncode == 0, res.stderr
    res = _cli(command, str(src), *extra, "-o", "/dev/full", "-q")
    assert "No space left on device" in _one_error_line(res, "/dev/full")
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_output_onto_a_socket_is_refused_and_left_alone(samples, tmp_path):
    import socket

    path = tmp_path / "sock"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(path))
        res = _cli("import", str(samples / GML), "-o", str(path))
    assert "block device or a socket" in _one_error_line(res, str(path))
    assert stat.S_ISSOCK(path.stat().st_mode)
    _no_part_files(tmp_path)


def test_output_onto_a_directory_is_refused(samples, tmp_path):
    res = _cli("import", str(samples / GML), "-o", str(tmp_path))
    assert "is a directory" in _one_error_line(res, str(tmp_path))


def test_output_through_a_symlink_replaces_the_file_and_keeps_the_link(samples, tmp_path):
    real = tmp_path / "real.city.json"
    real.write_text("old")
    link = tmp_path / "link.city.json"
    link.symlink_to(real)
    res = _cli("import", str(samples / GML), "-o", str(link), "-q")
    assert res.returncode == 0, res.stderr
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert validate_file(real) == []
    _no_part_files(tmp_path)


@pytest.mark.parametrize("command", ["import", "validate", "generate", "evaluate"])
def test_the_input_is_never_the_output(samples, tmp_path, command):
    """`import in.gml -o in.gml` used to exit 0 with in.gml turned into CityJSON."""
    name = GML if command == "import" else CITYJSON
    src = tmp_path / name
    shutil.copy(samples / name, src)
    before = src.read_bytes()
    args = {"import": ["import", str(src), "-o", str(src)],
            "validate": ["validate", str(src), "--report", str(src)],
            "generate": ["generate", str(src), "--method", "lod1", "-o", str(src)],
            "evaluate": ["evaluate", str(src), str(src), "--json", str(src)]}[command]
    res = _cli(*args)
    assert "is the input file" in _one_error_line(res, str(src))
    assert src.read_bytes() == before
    # the same file under another name (a hard link) is the same input
    alias = tmp_path / "alias.json"
    os.link(src, alias)
    res = _cli(*[str(alias) if a == str(src) and k > 2 else a for k, a in enumerate(args)])
    assert res.returncode == 2 and src.read_bytes() == before


def test_a_full_disk_leaves_no_truncated_output(samples, tmp_path):
    """The document's end failing (here: the file-size limit, as a full disk fails it) used to
    commit a truncated file: CityJSONWriter passed 'no exception' on to the atomic output."""
    out = tmp_path / "out.city.json"
    src = samples / "52350301_bldg_6697_op.gml"
    size = len(_cli("import", str(src), "-q").stdout.encode())
    limit = size * 9 // 10  # the writer's spooled parts fit; the document fails as it is copied

    def small_files() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = subprocess.run([sys.executable, "-m", "cityweaver", "import", str(src),
                          "-o", str(out)], capture_output=True, text=True, check=False,
                         preexec_fn=small_files)
    assert res.returncode == 2 and "File too large" in res.stderr.strip().splitlines()[-1]
    assert not out.exists()
    _no_part_files(tmp_path)


def test_sigterm_removes_the_temp_file(samples, tmp_path):
    """A run stopped with SIGTERM (a scheduler's stop) cleans up like Ctrl-C."""
    seq = _cli("import", str(samples / GML), "--seq", "-q").stdout.splitlines()
    out = tmp_path / "annotated.city.json"
    proc = subprocess.Popen([sys.executable, "-m", "cityweaver", "validate", "-", "-o",
                             str(out), "--fail-on", "never"], stdin=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdin is not None
    proc.stdin.write("\n".join(seq) + "\n")  # header and features; stdin stays open
    proc.stdin.flush()
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".*.part")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob(".*.part")), "validate opened its output"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM and "terminated" in err
    assert not out.exists()
    _no_part_files(tmp_path)


def test_an_output_that_cannot_be_created_names_the_path_given(samples, tmp_path):
    """Not our temp file's name: the path the user typed."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    target = blocker / "out.city.json"
    res = _cli("import", str(samples / GML), "-o", str(target))
    line = _one_error_line(res, str(target))
    assert ".part" not in line
    assert blocker.read_text() == "x"


def test_outputs_name_no_absolute_input_paths(samples, tmp_path):
    """Issue 18: metadata and reports named inputs by absolute path (``/home/…/x.gml``),
    leaking local folder and user names into shared files. Outside the working folder only the
    file name is kept; below it, the path relative to it."""
    out = tmp_path / "out.city.json"
    res = _cli("import", str(samples.resolve() / GML), "-o", str(out), "-q", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    assert str(samples.resolve()) not in text
    assert '"inputs":["51357382_bldg_6697_op.gml"]' in text
    gen, rep = tmp_path / "gen.city.json", tmp_path / "rep.json"
    res = _cli("generate", str(out), "--images", str(samples.resolve() / "tiles"), "-o",
               str(gen), "-q", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    res = _cli("validate", str(gen), "--report", str(rep), "-q", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for f in (gen, rep):
        assert str(samples.resolve()) not in f.read_text() and str(tmp_path) not in f.read_text()
    assert '"input_file":"gen.city.json"' in rep.read_text().replace(" ", "")


def _osaka_doc(samples) -> dict:
    import json

    return json.loads((samples / CITYJSON).read_text())


@pytest.mark.parametrize("case", ["nan_height", "nan_vertex", "huge_z"])
def test_non_finite_and_huge_numbers_never_reach_the_output(samples, tmp_path, case):
    """Issue 18: measuredHeight NaN was written as NaN (invalid JSON); a NaN vertex made
    translate NaN; z = 1e20 wrapped to -2^63 when quantised. Now: exit 2, one line naming the
    object, no output."""
    import json

    out = tmp_path / "out.city.json"
    if case == "nan_height":
        gml = (samples / GML).read_text(encoding="utf-8")
        start = gml.index("<bldg:measuredHeight")
        end = gml.index("</bldg:measuredHeight>", start)
        head = gml[start:end].split(">")[0] + ">"
        src = tmp_path / "nan.gml"
        src.write_text(gml[:start] + head + "NaN" + gml[end:], encoding="utf-8")
        res = _cli("import", str(src), "-o", str(out))
    else:
        doc = _osaka_doc(samples)
        doc["vertices"][3] = ([float("nan"), 0, 0] if case == "nan_vertex"
                              else [0, 0, int(1e20)])
        src = tmp_path / "bad.city.json"
        src.write_text(json.dumps(doc))
        res = _cli("generate", str(src), "--method", "lod1", "-o", str(out))
    line = _one_error_line(res)
    assert "finite" in line or "range" in line or "too far" in line, line
    assert not out.exists()
    _no_part_files(tmp_path)


@pytest.mark.parametrize("command", ["generate", "validate"])
def test_no_building_is_silently_lost_to_parent_links(samples, tmp_path, command):
    """Issue 18: a parent/child cycle (4 buildings in, 2 out) and a child whose parent is
    missing (4 in, 3 out) were lost with exit 0. Now an orphan is kept as a feature of its own
    (warning naming it), and a cycle is an error naming the objects."""
    import json

    def run(doc: dict) -> tuple[subprocess.CompletedProcess, Path]:
        src, out = tmp_path / "in.city.json", tmp_path / "out.city.json"
        src.write_text(json.dumps(doc))
        out.unlink(missing_ok=True)
        args = (["generate", str(src), "--method", "lod1"] if command == "generate"
                else ["validate", str(src), "--fail-on", "never"])
        return _cli(*args, "-o", str(out)), out

    doc = _osaka_doc(samples)
    ids = list(doc["CityObjects"])
    doc["CityObjects"][ids[2]]["parents"] = ["gone"]
    res, out = run(doc)
    assert res.returncode == 0, res.stderr
    assert f"{ids[2]}: parent 'gone' is not in the file" in res.stderr
    written = json.loads(out.read_text())["CityObjects"]
    assert set(ids) <= set(written) and "parents" not in written[ids[2]]
    assert validate_file(out) == []

    doc = _osaka_doc(samples)
    a, b = doc["CityObjects"][ids[0]], doc["CityObjects"][ids[1]]
    a["children"], b["parents"] = [ids[1]], [ids[0]]
    b["children"], a["parents"] = [ids[0]], [ids[1]]
    res, out = run(doc)
    line = _one_error_line(res, "in.city.json", "cycle", ids[0])
    assert "2 objects" in line and not out.exists()


def test_duplicate_ids_get_unique_keys(samples, tmp_path):
    """Issue 18: two Buildings with one gml:id became duplicate JSON keys (a reader keeps
    one). Now the second gets a suffix, keeps the original id in cw_original_id, and a warning
    names it; the README says so."""
    import json

    gml = (samples / GML).read_text(encoding="utf-8")
    start = gml.index("<core:cityObjectMember>")
    end = gml.index("</core:cityObjectMember>", start) + len("</core:cityObjectMember>")
    src = tmp_path / "dup.gml"
    src.write_text(gml[:end] + gml[start:end] + gml[end:], encoding="utf-8")
    out = tmp_path / "out.city.json"
    res = _cli("import", str(src), "-o", str(out))
    assert res.returncode == 0, res.stderr
    objects = json.loads(out.read_text())["CityObjects"]
    dup = [k for k, o in objects.items() if "cw_original_id" in o.get("attributes", {})]
    assert len(dup) == 1 and dup[0].endswith("_2")
    original = objects[dup[0]]["attributes"]["cw_original_id"]
    assert original in objects and f"duplicate CityObject id {original!r}" in res.stderr
    assert len(objects) == 1 + len(json.loads(_cli("import", str(samples / GML)).stdout)
                                   ["CityObjects"])
    assert validate_file(out) == []


@pytest.mark.parametrize("damage", ["minus_one", "string", "float", "null", "too_big",
                                    "too_deep", "too_shallow", "solid_of_surfaces"])
@pytest.mark.parametrize("command", ["generate", "validate", "evaluate"])
def test_bad_vertex_indices_are_one_line_errors(samples, tmp_path, damage, command):
    """Issue 18: index -1 silently became the last vertex (evaluate: 22.8 m RMSE), "3", 1.5
    and null were copied into schema-invalid output, wrong depths crashed. The reader now
    checks every geometry once: exit 2, one line naming the file and the object."""
    import json

    doc = _osaka_doc(samples)
    oid = next(iter(doc["CityObjects"]))
    geom = doc["CityObjects"][oid]["geometry"][-1]
    assert geom["type"] == "Solid"
    ring = geom["boundaries"][0][0][0]
    if damage == "minus_one":
        ring[0] = -1
    elif damage == "string":
        ring[0] = str(ring[0])
    elif damage == "float":
        ring[0] = ring[0] + 0.5
    elif damage == "null":
        ring[0] = None
    elif damage == "too_big":
        ring[0] = len(doc["vertices"]) + 10**12
    elif damage == "too_deep":
        geom["boundaries"] = [geom["boundaries"]]
    elif damage == "too_shallow":
        geom["boundaries"] = geom["boundaries"][0]
    else:
        geom["type"] = "Solid"
        geom["boundaries"] = geom["boundaries"][0]  # a MultiSurface's nesting
    src = tmp_path / "bad.city.json"
    src.write_text(json.dumps(doc))
    out = tmp_path / "out.json"
    args = {"generate": ["generate", str(src), "--method", "lod1", "-o", str(out)],
            "validate": ["validate", str(src), "-o", str(out)],
            "evaluate": ["evaluate", str(samples / CITYJSON), str(src), "--json", str(out)]}
    res = _cli(*args[command])
    _one_error_line(res, "bad.city.json", oid)
    assert not out.exists()
    _no_part_files(tmp_path)


def test_a_zip_member_with_a_bad_crc_is_a_one_line_error(samples, tmp_path):
    """Issue 18: zipfile.BadZipFile ("Bad CRC-32") was a traceback with exit 1."""
    import zipfile

    good = tmp_path / "good.zip"
    with zipfile.ZipFile(good, "w", zipfile.ZIP_STORED) as zf:
        zf.write(samples / GML, "udx/bldg/" + GML)
    data = bytearray(good.read_bytes())
    pos = data.index(b"<bldg:measuredHeight")  # a byte of the member's content, not a header
    data[pos + 1] ^= 0x01
    bad = tmp_path / "bad.zip"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out.city.json"
    res = _cli("import", str(bad), "-o", str(out))
    assert "damaged zip member" in _one_error_line(res, "bad.zip!udx/bldg/" + GML)
    assert not out.exists()
    _no_part_files(tmp_path)


def test_a_zip_member_inflating_to_a_huge_text_node_stops_in_one_line(samples, tmp_path):
    """Issue 18: a member that inflates to gigabytes of one text node was read whole (2.3 GB
    peak RSS for 2 GiB). libxml2's 10 MB text limit stays on: a 12 MB posList (12 kB zipped)
    stops there, with the member and line named, and peak memory stays near a normal run's."""
    import zipfile

    gml = (samples / GML).read_text(encoding="utf-8")
    at = gml.index("<gml:posList>") + len("<gml:posList>")
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("udx/bldg/" + GML, gml[:at] + "1 " * (6 << 20) + gml[at:])
    assert bomb.stat().st_size < 100_000
    out = tmp_path / "out.city.json"
    rss = tmp_path / "rss"
    # the command's own peak: VmHWM of its address space (ru_maxrss keeps the high-water mark
    # across fork and exec, so it would report the large pytest process that started it)
    script = ("import runpy, sys\n"
              "sys.argv = ['cityweaver', *sys.argv[2:]]\n"
              "try:\n    runpy.run_module('cityweaver', run_name='__main__')\n"
              "finally:\n"
              "    hwm = [ln.split()[1] for ln in open('/proc/self/status')"
              " if ln.startswith('VmHWM:')][0]\n"
              "    open(RSS, 'w').write(hwm)\n").replace("RSS", repr(str(rss)))
    res = subprocess.run([sys.executable, "-c", script, "--", "import", str(bomb), "-o",
                          str(out)], capture_output=True, text=True, check=False)
    line = _one_error_line(res, "bomb.zip!udx/bldg/" + GML)
    assert "10 MB limit" in line
    assert int(rss.read_text()) / 1024 < 400  # MB
    assert not out.exists()
    _no_part_files(tmp_path)


def test_a_doctype_behind_a_long_comment_is_refused(samples, tmp_path):
    """Issue 18: the DOCTYPE check looked at the first 64 KiB only; behind a 70 kB comment a
    DOCTYPE was accepted and its entities silently became ''."""
    gml = (samples / GML).read_text(encoding="utf-8")
    decl_end = gml.index("?>") + 2
    root = gml.index("<core:CityModel")
    doctype = '<!DOCTYPE core:CityModel [<!ENTITY e "expanded">]>\n'
    src = tmp_path / "doctype.gml"
    src.write_text(gml[:decl_end] + "\n<!-- " + "x" * 70_000 + " -->\n" + doctype
                   + gml[root:].replace("<bldg:measuredHeight", "&e;<bldg:measuredHeight", 1),
                   encoding="utf-8")
    out = tmp_path / "out.city.json"
    res = _cli("import", str(src), "-o", str(out))
    assert "DOCTYPE" in _one_error_line(res, "doctype.gml")
    assert not out.exists()


def test_an_absurd_height_is_named_not_built(samples, tmp_path):
    """Issue 18: measuredHeight 1e9 built a building a million km tall, silently."""
    import json

    doc = _osaka_doc(samples)
    oid = next(iter(doc["CityObjects"]))
    doc["CityObjects"][oid]["attributes"]["measuredHeight"] = 1e9
    for geom in doc["CityObjects"][oid]["geometry"]:  # no LoD2 left to pass through
        geom["lod"] = "0" if geom["type"] == "MultiSurface" else geom["lod"]
    src, out = tmp_path / "tall.city.json", tmp_path / "out.city.json"
    src.write_text(json.dumps(doc))
    res = _cli("generate", str(src), "--method", "lod1", "-o", str(out))
    assert res.returncode == 1 and "implausible height 1e+09 m" in res.stderr
    written = json.loads(out.read_text())["CityObjects"][oid]["attributes"]
    assert written["cw_method"] == "failed" and "implausible" in written["cw_failure"]
    assert validate_file(out) == []


def test_a_nul_byte_is_a_one_line_error(samples, tmp_path):
    """Issue 18: libxml2's message ends in a newline, so the error took two lines."""
    gml = (samples / GML).read_bytes()
    pos = gml.index(b"<bldg:measuredHeight")
    src = tmp_path / "nul.gml"
    src.write_bytes(gml[:pos] + b"\x00" + gml[pos:])
    res = _cli("import", str(src), "-o", str(tmp_path / "out.city.json"))
    _one_error_line(res, "nul.gml")
    assert not (tmp_path / "out.city.json").exists()


def test_a_full_stdout_is_named(samples):
    """Issue 18: errors writing stdout named no file."""
    with open("/dev/full", "w") as full:
        res = subprocess.run([sys.executable, "-m", "cityweaver", "import", str(samples / GML),
                              "-q"], stdout=full, stderr=subprocess.PIPE, text=True, check=False)
    assert "stdout" in _one_error_line(res) and "No space left" in res.stderr
