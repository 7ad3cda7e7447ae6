"""``cityweaver merge OUT_DIR``: a cluster job's shards joined into one CityJSON (or Seq).

The manifest says which units the job has, in input order; every unit whose record says
done contributes its shard, read back as features (real coordinates) and written again by the
library's writer, so the result has one ``transform``, one ``geographicalExtent`` and unique
ids, exactly as a single-process run over the same inputs writes them. The header is the
first shard's (for import: with ``cw_import.inputs`` the job's INPUTS and ``citygmlVersion``
the union over the shards), with the extent the units' records give. Units not done are
named in a warning and left out (exit code 1).

:func:`canonical_text` is the order-free form two outputs are compared in: objects sorted by
id, geometry boundaries holding their vertices' millimetre coordinates instead of indices.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.cluster.records import DONE, MANIFEST, read_record
from cityweaver.cluster.units import RECORD_SUFFIX
from cityweaver.errors import InputError
from cityweaver.io.cityjson import write_stream
from cityweaver.io.cityjson.reader import CityJSONStream
from cityweaver.io.features import ChainStream
from cityweaver.io.jsonfile import read_json_object


@dataclass
class MergeResult:
    """How many buildings were written, from which units, and which units were missing."""

    buildings: int
    units: list[str]
    missing: list[tuple[str, str]] = field(default_factory=list)  # (unit, its state / error)


def job_manifest(out_dir: Path) -> dict[str, Any]:
    """OUT_DIR's manifest, or a one-line InputError when OUT_DIR holds no cluster job."""
    return read_json_object(out_dir / MANIFEST, "manifest",
                            missing="no manifest.json: not the output folder of a cluster "
                                    "job (cityweaver COMMAND INPUTS --cluster ... -o OUT_DIR)",
                            missing_at=str(out_dir))


def done_shards(out_dir: Path, man: dict[str, Any]) -> tuple[list[tuple[str, Path]],
                                                             list[tuple[str, str]]]:
    """(unit, shard) of every done unit in manifest order, and (unit, why) of the others.

    A unit counts as done by its record (the worker's word), not the manifest's row, which
    may lag behind when the client was killed."""
    shards, missing = [], []
    for row in man.get("units") or []:
        name = str(row.get("unit"))
        record = read_record(out_dir / str(row.get("record")))
        shard = out_dir / str(row.get("shard"))
        if (record and record.get("status") == DONE
                and record.get("options_hash") == man.get("options_hash") and shard.is_file()):
            shards.append((name, shard))
        else:
            why = (record or {}).get("error") or (record or {}).get("status") or "pending"
            missing.append((name, str(why)))
    return shards, missing


def _header(out_dir: Path, shards: list[tuple[str, Path]], man: dict[str, Any], seq: bool
            ) -> dict[str, Any]:
    """The merged header's metadata: the first shard's, with the job's inputs, every
    shard's CityGML versions and the extent of the units' records (what a single-process
    run writes: the extent of the real coordinates, before they were rounded)."""
    metas = [_shard_metadata(path) for _, path in shards]
    first = dict(metas[0]) if metas else {}
    extents = [e for name, _ in shards
               if (e := (read_record(out_dir / f"{name}{RECORD_SUFFIX}") or {}).get("extent"))]
    if not seq and extents and len(extents) == len(shards):  # a Seq header has none
        lo = [min(e[i] for e in extents) for i in range(3)]
        hi = [max(e[i + 3] for e in extents) for i in range(3)]
        first["geographicalExtent"] = [*lo, *hi]
    if "cw_import" in first and man.get("command") == "import":
        versions = sorted({v for m in metas for v in (m.get("cw_import") or {})
                           .get("citygmlVersion", [])})
        first["cw_import"] = {**first["cw_import"], "inputs": man.get("inputs")
                              or first["cw_import"].get("inputs"), "citygmlVersion": versions}
    return first


def _shard_metadata(path: Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        head = json.loads(fh.readline() or "{}")
    meta = head.get("metadata") or {}
    return {k: v for k, v in meta.items() if k not in ("referenceSystem", "geographicalExtent")}


def merge(out_dir: str | Path, target: str | None, seq: bool = False) -> MergeResult:
    """Join the done units' shards of ``out_dir`` into ``target`` (atomically)."""
    out = Path(out_dir)
    man = job_manifest(out)
    shards, missing = done_shards(out, man)
    if not shards:
        raise InputError("no unit of this job is done: nothing to merge", str(out))
    stream = ChainStream([CityJSONStream(path) for _, path in shards])
    n = write_stream(stream, target, seq=seq, metadata=_header(out, shards, man, seq))
    return MergeResult(n, [name for name, _ in shards], missing)


def canonical_text(path: str | Path) -> str:
    """``path``'s buildings in an order-free form: sorted by id, every boundary index
    replaced by its vertex in integer millimetres, with the header's metadata and CRS."""
    stream = CityJSONStream(path)
    objects: dict[str, Any] = {}
    for feature in stream:
        mm = np.rint(np.asarray(feature.vertices, dtype=np.float64) * 1000).astype(np.int64)
        table = mm.tolist()
        for oid, obj in feature.city_objects.items():
            obj = dict(obj)
            if obj.get("geometry"):
                obj["geometry"] = [{**g, "boundaries": _deref(g.get("boundaries"), table)}
                                   for g in obj["geometry"]]
            objects[oid] = obj
    meta = dict(stream.header.get("metadata") or {})
    return json.dumps({"epsg": stream.epsg, "metadata": meta,
                       "CityObjects": dict(sorted(objects.items()))},
                      sort_keys=True, ensure_ascii=False, separators=(",", ":"))


def _deref(boundaries: Any, table: list[list[int]]) -> Any:
    if isinstance(boundaries, list):
        return [_deref(b, table) for b in boundaries]
    if isinstance(boundaries, int):
        return table[boundaries]
    return boundaries


__all__ = ["MergeResult", "canonical_text", "done_shards", "job_manifest", "merge"]
