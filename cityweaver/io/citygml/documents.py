"""Where CityGML comes from: files, folders (PLATEAU ``udx/bldg``) and zips read in place.

Every input becomes a list of :class:`GMLSource` objects that can be opened as a binary stream
and know how to find the dataset's code lists (``codeSpace`` paths are relative to the GML file,
inside the zip or on disk). Zip members are streamed with ``ZipFile.open``; nothing is unpacked.
"""

from __future__ import annotations

import functools
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from cityweaver.errors import InputError
from cityweaver.io.citygml.codelists import CodelistResolver, folder_resolver, zip_resolver
from cityweaver.io.files import folder_files


@dataclass
class GMLSource:
    """One CityGML document: a display name, an opener, its size and its code lists."""

    name: str
    open: Callable[[], IO[bytes]]
    size: int
    codelists: Callable[[], CodelistResolver]
    found: bool = False  # found by walking a folder (not named by the user)


def _prefer_bldg(names: list[str]) -> list[str]:
    """PLATEAU datasets hold many themes; buildings live in ``udx/bldg/``."""
    bldg = [n for n in names if "/udx/bldg/" in "/" + n.replace("\\", "/")]
    return bldg or names


def _file_source(path: Path, found: bool = False) -> GMLSource:
    return GMLSource(str(path), lambda: open(path, "rb"), path.stat().st_size,
                     lambda: folder_resolver(str(path)), found)


def _zip_sources(path: Path) -> list[GMLSource]:
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputError("not a zip archive (or a damaged one)", str(path)) from None
    infos = [i for i in zf.infolist() if not i.is_dir() and i.filename.lower().endswith(".gml")]
    names = _prefer_bldg(sorted(i.filename for i in infos))
    if not names:
        raise InputError("zip archive has no CityGML (.gml) file", str(path))
    sizes = {i.filename: i.file_size for i in infos}
    return [GMLSource(f"{path}!{n}", functools.partial(zf.open, n), sizes[n],
                      functools.partial(zip_resolver, zf, n)) for n in names]


def _zip_member(raw: str) -> GMLSource | None:
    """``ARCHIVE.zip!MEMBER`` (the name a zip member's source has) as that one member's
    source, or None when ``raw`` is no such name; a cluster job's unit is one member."""
    cut = raw.lower().find(".zip!")
    if cut < 0:
        return None
    path, member = Path(raw[:cut + 4]), raw[cut + 5:]
    if not path.is_file():
        return None
    try:
        zf = zipfile.ZipFile(path)
        size = zf.getinfo(member).file_size
    except zipfile.BadZipFile:
        raise InputError("not a zip archive (or a damaged one)", str(path)) from None
    except KeyError:
        raise InputError("no such member in the zip archive", raw) from None
    return GMLSource(raw, functools.partial(zf.open, member), size,
                     functools.partial(zip_resolver, zf, member))


def documents(inputs: list[str]) -> list[GMLSource]:
    """Files, folders (recursively, ``udx/bldg/*.gml`` when present) and zips → sources.

    ``ARCHIVE.zip!MEMBER`` names one member of a zip (as each zip member's source is named).

    Folders are searched by :func:`cityweaver.io.files.folder_files`: their ``.gml`` files
    first (in path order), then the members of their zips, zip by zip.
    """
    out: list[GMLSource] = []
    for raw in inputs:
        p = Path(raw)
        if not p.exists():
            member = _zip_member(raw)
            if member is None:
                raise InputError("no such file or folder", raw)
            out.append(member)
            continue
        if p.is_dir():
            found = folder_files(p, (".gml", ".zip"))
            files = [f for f in found if f.lower().endswith(".gml")]
            zips = sorted(Path(f) for f in found if f.lower().endswith(".zip"))
            if not files and not zips:
                raise InputError("folder has no CityGML (.gml) or zip file", raw)
            out += [_file_source(Path(f), found=True) for f in _prefer_bldg(files)]
            for z in zips:
                out += _zip_sources(z)
        elif p.suffix.lower() == ".zip":
            out += _zip_sources(p)
        else:
            out.append(_file_source(p))
    return out
