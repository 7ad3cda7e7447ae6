"""Train / validation split by area, never by building.

An area is the mesh code of a PLATEAU file (both releases of one mesh fall together) or the
source file otherwise (:func:`cityweaver.geo.areas.area_of`). Areas are assigned per source in
a fixed hash order, greedily, until validation holds ``1 - split`` of the source's LoD2
buildings (counted by a quick scan of the files for LoD2 markers before the build), so
neighbouring buildings never straddle train and validation.
"""

from __future__ import annotations

import os
import re
import zlib
from collections.abc import Sequence

from cityweaver.geo.areas import area_of, source_label

_LOD2_MARKERS = re.compile(rb'lod2Solid>|"lod"\s*:\s*"?2')


def lod2_weight(path: str) -> int:
    """A quick estimate of a file's LoD2 buildings: LoD2 solid / geometry markers in its
    bytes (read in blocks, flat memory); the file size in KiB where there is none to count
    (zips, stdin), so such files still weigh something."""
    if path == "-":
        return 0
    if path.lower().endswith(".zip"):
        return os.path.getsize(path) // 1024
    n, tail = 0, b""
    with open(path, "rb") as fh:
        while block := fh.read(1 << 23):
            buf = tail + block
            n += len(_LOD2_MARKERS.findall(buf))
            tail = buf[-32:]
            n -= len(_LOD2_MARKERS.findall(tail))  # counted again with the next block
    return n


def assign_splits(files: Sequence[str], split: float) -> dict[str, str]:
    """area → "train" | "val": per source, areas in hash order go to val until it holds
    ``1 - split`` of that source's LoD2 buildings (estimated by :func:`lod2_weight`); a source
    with a single area stays in train."""
    sizes: dict[str, dict[str, int]] = {}
    for f in files:
        size = lod2_weight(f)
        by_area = sizes.setdefault(source_label(f), {})
        by_area[area_of(f)] = by_area.get(area_of(f), 0) + size
    out: dict[str, str] = {}
    for areas in sizes.values():
        total = sum(areas.values())
        target = (1.0 - split) * total
        val = 0
        order = sorted(areas, key=lambda a: (zlib.crc32(a.encode()), a))
        for a in order:
            size = areas[a]
            take = size > 0 and len(areas) > 1 and val < target and (
                val + size <= 1.5 * target or (val == 0 and size <= 0.5 * total))
            out[a] = "val" if take else "train"
            val += size if take else 0
        if all(out[a] == "val" for a in areas):  # keep at least one training area
            out[order[0]] = "train"
    return out
