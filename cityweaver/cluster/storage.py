"""Inputs on shared or object storage: fsspec URLs (``file://``, ``s3://``, ``gs://``, ...).

Dask users keep their data where every worker can reach it, and name it by URL. The readers
of :mod:`cityweaver.io` read local files (they seek, and zips need random access), so a URL
input is made local first: ``file://`` is the local path itself; any other protocol is copied
by fsspec, streamed, into a temporary file on the worker, which is deleted when the unit is
done. fsspec (and the protocol's own package, e.g. ``s3fs``) is needed only for URL inputs.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

from cityweaver.errors import InputError

URL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]+://")
INSTALL_HINT = "pip install 'cityweaver[cluster]'"


def is_url(text: str) -> bool:
    """Whether ``text`` is a URL (``scheme://...``) rather than a local path."""
    return bool(URL.match(text))


def file_url_path(url: str) -> str:
    """The local path of a ``file://`` URL (``file:///data/x.gml`` → ``/data/x.gml``)."""
    parsed = urlparse(url)
    if parsed.netloc not in ("", "localhost"):
        raise InputError("a file:// URL must name a local path (file:///...)", url)
    return unquote(parsed.path)


def _fsspec() -> Any:
    """fsspec, imported when a URL input needs it (it is part of the cluster extra)."""
    try:
        import fsspec  # optional: only URL inputs need it
    except ImportError:
        raise InputError(f"URL inputs need fsspec: {INSTALL_HINT}") from None
    return fsspec


def expand_url(url: str, suffixes: tuple[str, ...]) -> list[str]:
    """The files a URL stands for: itself, or the matching files below it when it names a
    folder (recursively, sorted), each as a URL of the same protocol."""
    if url.startswith("file://"):
        return [url]  # the caller expands local paths; file:// is turned into one
    fsspec = _fsspec()
    try:
        fs, path = fsspec.core.url_to_fs(url)
        protocol = url.split("://", 1)[0]
        if not fs.isdir(path):
            if not fs.exists(path):
                raise InputError("no such file or folder", url)
            return [url]
        found = sorted(p for p in fs.find(path) if p.lower().endswith(suffixes))
    except (OSError, ValueError, ImportError) as e:
        raise InputError(f"cannot list ({e})", url) from None
    if not found:
        raise InputError("no CityGML or CityJSON files below this URL", url)
    return [f"{protocol}://{p}" for p in found]


def url_signature(url: str) -> dict[str, Any]:
    """Size (and modification time where known) of a URL input, for the resume check."""
    if url.startswith("file://"):
        return local_signature(file_url_path(url))
    fs, path = _fsspec().core.url_to_fs(url)
    info = fs.info(path)
    return {"size": int(info.get("size") or 0), "mtime": str(info.get("mtime") or
                                                             info.get("LastModified") or "")}


def local_signature(path: str) -> dict[str, Any]:
    """Size and modification time (ns) of a local input: a changed input is redone."""
    st = os.stat(path)
    return {"size": st.st_size, "mtime": st.st_mtime_ns}


@contextlib.contextmanager
def local_copy(source: str) -> Iterator[str]:
    """A local path holding ``source``: the path itself, the path of a ``file://`` URL, or a
    temporary copy of any other URL (removed on exit), keeping its file name so that readers
    that go by suffix (``.zip``, ``.gml``, ``.city.json``) see the same name."""
    if not is_url(source):
        yield source
        return
    if source.startswith("file://"):
        yield file_url_path(source)
        return
    name = Path(urlparse(source).path).name or "input"
    folder = tempfile.mkdtemp(prefix="cityweaver-url-")
    target = os.path.join(folder, name)
    try:
        try:
            with _fsspec().open(source, "rb") as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read ({e})", source) from None
        yield target
    finally:
        shutil.rmtree(folder, ignore_errors=True)


__all__ = ["INSTALL_HINT", "expand_url", "file_url_path", "is_url", "local_copy",
           "local_signature", "url_signature"]
