"""Start-up (issue 21): `cityweaver --version` before click and numpy, one BLAS thread unless
the user chose, each command importing only what it needs. Timings: bench/startup.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cityweaver import __version__
from cityweaver.cli import THREAD_VARIABLES, limit_threads, main

SAMPLES = Path(__file__).resolve().parent.parent / "data" / "samples"

# runs the console-script entry with the given arguments, then reports what it imported and
# the thread variables it left in the environment
PROBE = """
import json, os, sys
sys.argv = ["cityweaver", *json.loads(sys.argv[1])]
from cityweaver.cli import entry
try:
    entry()
except SystemExit:
    pass
sys.stderr.write("\\nPROBE " + json.dumps({
    "modules": sorted(m for m in sys.modules if "." not in m),
    "dotted": sorted(m for m in sys.modules if m.startswith(("cityweaver.", "numpy."))),
    "env": {v: os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                           "MKL_NUM_THREADS")}}) + "\\n")
"""


def _probe(args: list[str], **env: str) -> tuple[str, dict]:
    clean = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    proc = subprocess.run([sys.executable, "-c", PROBE, json.dumps(args)], capture_output=True,
                          text=True, env={**clean, **env}, check=True)
    line = next(x for x in proc.stderr.splitlines() if x.startswith("PROBE "))
    return proc.stdout, json.loads(line[len("PROBE "):])


def test_version_answered_before_click_and_numpy():
    out, seen = _probe(["--version"])
    assert out == CliRunner().invoke(main, ["--version"]).output == \
        f"cityweaver, version {__version__}\n"
    assert not {"click", "numpy"} & set(seen["modules"])


def test_help_lists_commands_without_loading_them():
    out, seen = _probe(["--help"])
    assert "validate" in out and "generate" in out
    assert not {"numpy", "torch", "shapely"} & set(seen["modules"])


def test_validate_and_import_load_only_what_they_need(tmp_path):
    _, seen = _probe(["validate", str(SAMPLES / "osaka_51357382.city.json"), "-q"])
    assert not {"torch", "scipy", "pyproj", "matplotlib", "PIL"} & set(seen["modules"])
    assert {"numpy", "shapely"} <= set(seen["modules"])
    assert seen["env"] == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                           "MKL_NUM_THREADS": "1"}
    _, seen = _probe(["import", str(SAMPLES / "51357382_bldg_6697_op.gml"), "-o",
                      str(tmp_path / "o.city.json"), "-q"])
    assert not {"torch", "scipy", "shapely", "matplotlib", "PIL"} & set(seen["modules"])


def test_validate_of_cityjson_skips_the_cluster_package_lxml_and_numpy_ma(tmp_path):
    """What a plain validate of a CityJSON file does not need, it does not import: the cluster
    package (only --cluster), lxml and the CityGML reader (only CityGML input), numpy.ma
    (which plain np.unique and np.median pull in); a report is still written."""
    _, seen = _probe(["validate", str(SAMPLES / "osaka_51357382.city.json"), "--report",
                      str(tmp_path / "r.json"), "-q"])
    assert "lxml" not in seen["modules"]
    assert not [m for m in seen["dotted"] if m.split(".")[:2] in (
        ["cityweaver", "cluster"], ["numpy", "ma"]) or m.startswith("cityweaver.io.citygml")]
    assert "cityweaver.quality.validate" in seen["dotted"]
    assert json.loads((tmp_path / "r.json").read_text())["bmqi_overview"]["median"] > 0.9


@pytest.mark.parametrize(("args", "environ", "expected"), [
    (["validate", "x.json"], {}, {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                                  "MKL_NUM_THREADS": "1"}),
    (["-q", "import", "x.gml"], {}, {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                                     "MKL_NUM_THREADS": "1"}),
    (["train", "D", "-o", "R"], {}, {"OPENBLAS_NUM_THREADS": "1"}),   # torch keeps its own
    (["generate", "x.json"], {}, {"OPENBLAS_NUM_THREADS": "1"}),
    (["validate", "x.json"], {"OMP_NUM_THREADS": "4"}, {"OMP_NUM_THREADS": "4"}),  # the user's
    (["validate", "x.json"], {"OPENBLAS_NUM_THREADS": "2"}, {"OPENBLAS_NUM_THREADS": "2"}),
])
def test_thread_variables_only_where_the_user_set_none(args, environ, expected):
    env = dict(environ)
    limit_threads(args, env)
    assert env == expected
