"""The package without Dask (issue 19): everything but --cluster works, and --cluster says
in one line how to add it. Runs everywhere: Dask is made unimportable in the subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GML = sorted((ROOT / "data" / "samples").glob("*.gml"))
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def test_without_dask_the_package_works_and_cluster_says_how_to_install(tmp_path):
    """Dask made unimportable: a plain import runs, --cluster is one error line naming the
    extra, exit 2."""
    code = ("import sys; sys.modules['distributed'] = None; sys.modules['dask'] = None; "
            "sys.modules['fsspec'] = None; from cityweaver.cli import entry; "
            "sys.argv = ['cityweaver'] + sys.argv[1:]; entry()")

    def run(*args: object) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code, *map(str, args)],
                              capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=120)

    ok = run("import", GML[0], "-o", tmp_path / "a.city.json", "-q")
    assert ok.returncode == 0, ok.stderr
    no = run("import", GML[0], "--cluster", "local:1", "-o", tmp_path / "job")
    assert no.returncode == 2
    assert no.stderr.strip().splitlines() == [
        "cityweaver: error: --cluster needs Dask distributed: pip install 'cityweaver[cluster]'"]
    usage = run("import", GML[0], "--cluster", "local:1")
    assert usage.returncode == 2 and "-o OUT_DIR" in usage.stderr
