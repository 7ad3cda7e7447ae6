"""Byte-compile the cityweaver package before timing its start-up.

An installed package has its ``.pyc`` files (pip compiles them; a source checkout writes them
on first import). With ``PYTHONDONTWRITEBYTECODE`` set, as on the project's shared host, an
editable install never gets them, and every run compiles each imported module from source:
about 0.15 s of CPU per `cityweaver validate` there, a cost no user has. The benches that time
whole runs call :func:`compile_package` first (``__pycache__`` is git-ignored); Python checks
each ``.pyc`` against its source, so an edited module is never run stale.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "cityweaver"


def compile_package() -> None:
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(PACKAGE)], check=True,
                   stdout=subprocess.DEVNULL)
