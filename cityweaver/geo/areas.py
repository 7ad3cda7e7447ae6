"""What area a file of buildings stands for: a PLATEAU mesh code, else the file itself.

Two questions, one rule for the mesh code (:func:`file_meshcode`):

- :func:`area_name` names the area of a file in reports (``evaluate``'s per-area tables):
  ``53392546_bldg_6697_2_op.gml`` → ``53392546``, ``3-20-DELFSHAVEN.city.json`` →
  ``3-20-DELFSHAVEN``;
- :func:`area_of` is the unit a dataset is split by, so that neighbouring buildings never
  straddle train and validation: ``PLATEAU/53392546`` (both releases of one mesh fall
  together), else ``<source>/<folder>/<file stem>``; :func:`source_label` names the
  collection (PLATEAU, NRW, 3DBAG, ...) from the words in the path.
"""

from __future__ import annotations

from pathlib import Path

from cityweaver.geo import meshcode

AREA_LEN = 64  # characters of an area key (the dataset's fixed-width string column)
# path keywords → source label (first match wins); others fall back to the parent folder name
SOURCE_KEYWORDS = (("plateau", "PLATEAU"), ("nrw", "NRW"), ("citygml-de", "NRW"),
                   ("3dbag", "3DBAG"), ("rotterdam", "Rotterdam"), ("vienna", "Vienna"),
                   ("wien", "Vienna"), ("zurich", "Zürich"), ("zürich", "Zürich"),
                   ("denhaag", "DenHaag"), ("den_haag", "DenHaag"), ("citygml-nl", "NL"),
                   ("conformance", "conformance"))
NAME_SUFFIXES = (".city.jsonl", ".city.json", ".jsonl", ".json", ".gml", ".xml", ".zip",
                 ".cjseq")


def file_meshcode(path: str | Path, min_digits: int = 4) -> str | None:
    """The JIS X 0410 mesh code a file's name starts with (at least ``min_digits`` long)."""
    code = meshcode.code_from_name(Path(str(path)).name)
    return code if code is not None and len(code) >= min_digits else None


def area_name(path: str | Path) -> str:
    """The area a file stands for in reports: its mesh code (6+ digits), else its name
    without the building-file suffix; ``-`` (stdin) is ``stdin``."""
    if str(path) == "-":
        return "stdin"
    code = file_meshcode(path, min_digits=6)
    if code is not None:
        return code
    name = Path(str(path)).name
    for suffix in NAME_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def source_label(path: str) -> str:
    """Which collection a file belongs to (PLATEAU, NRW, 3DBAG, Rotterdam, ...)."""
    low = path.lower().replace("\\", "/")
    for key, label in SOURCE_KEYWORDS:
        if key in low:
            return label
    if file_meshcode(path):
        return "PLATEAU"
    return Path(path).parent.name or "stdin"


def area_of(path: str) -> str:
    """The dataset's split unit: ``<source>/<mesh code>``, else ``<source>/<folder>/<stem>``."""
    code = file_meshcode(path, min_digits=6)
    src = source_label(path)
    if code is not None:
        return f"{src}/{code}"
    stem = Path(path).name.split(".")[0]
    return f"{src}/{Path(path).parent.name}/{stem}"[:AREA_LEN]


__all__ = ["area_name", "area_of", "file_meshcode", "source_label"]
