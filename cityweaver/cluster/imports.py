"""``import --cluster``: one CityGML document (a file or a zip member) into its shard.

The unit's work is the single-process import's library call on one document, so a shard
holds what ``cityweaver import DOCUMENT --seq`` writes, in the CRS the whole job writes in
(:func:`job_crs`). The records' stats sum to the single-process summary (:func:`import_stats`).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from cityweaver.cluster.extent import Extent
from cityweaver.cluster.storage import local_copy
from cityweaver.cluster.tasks import UnitTask
from cityweaver.errors import InputError
from cityweaver.io.citygml import read_citygml
from cityweaver.io.cityjson import write_stream


def job_crs(sources: list[str], crs: str, crs_override: str | None) -> str:
    """The CRS every unit of an import job writes in: ``crs`` itself unless ``auto``, else
    the one a single-process import of all the inputs chooses, the first building's (its
    JGD2011 zone), as ``EPSG:N``; then the shards merge, into the bytes of that run. Read
    from the first unit that has a building; ``auto`` stays when none has one."""
    if crs.strip().lower() != "auto":
        return crs
    for source in sources:
        try:
            with local_copy(source) as path:
                stream = read_citygml([path], crs=crs, crs_override=crs_override)
                for _ in stream:
                    return f"EPSG:{stream.epsg}"
        except InputError:  # a bad unit fails on its worker, with its own message
            continue
    return crs


def import_work(task: UnitTask, path: str, shard: Path, record: dict[str, Any]
                ) -> dict[str, Any]:
    """Import one CityGML document into ``shard``; its stats for the record and summary."""
    options = task.options
    stream = read_citygml([path], lod=options["lod"], crs=options["crs"],
                          crs_override=options["crs_override"])
    extent = Extent(stream)
    write_stream(extent, str(shard), seq=True)
    stats: dict[str, Any] = {k: v for k, v in stream.stats.items()
                             if isinstance(v, (int, float)) and not isinstance(v, bool)}
    stats["unknown_tags"] = dict(Counter(stream.stats.get("unknown_tags") or {}))
    stats["warning_messages"] = list(stream.stats.get("warning_messages") or [])[:10]
    return {"buildings": int(stats.get("buildings", 0)), "epsg": stream.epsg, "stats": stats,
            "extent": extent.value()}


def import_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Import stats summed over units (what ``import_cmd.summary_lines`` prints)."""
    total: dict[str, Any] = {}
    tags: Counter[str] = Counter()
    for r in records:
        stats = r.get("stats") or {}
        for k, v in stats.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                total[k] = total.get(k, 0) + v
        tags.update(stats.get("unknown_tags") or {})
    total["unknown_tags"] = tags
    for key in ("files", "bytes", "buildings", "parts", "installations", "geometries",
                "surfaces", "attributes", "attributes_decoded", "geometry_problems"):
        total.setdefault(key, 0)
    return total


__all__ = ["import_stats", "import_work", "job_crs"]
