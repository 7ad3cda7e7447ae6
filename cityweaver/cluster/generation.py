"""``generate --cluster``: one input's buildings generated into its shard, the model once
per worker.

The generation method (the roof model, loaded from its checkpoint) is created once per
worker process and options, in :data:`_METHODS`, not once per unit: a worker that runs 500
units loads the model once, and a record says whether its unit paid for the load
(``model_loaded``). The unit's chunks are numbered from 0, so its seeds and batches follow
the unit alone (:class:`cityweaver.generate.stream.GenerateStream`).
"""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path
from typing import Any

from cityweaver.cluster.extent import Extent
from cityweaver.cluster.tasks import UnitTask
from cityweaver.generate import methods
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.stream import GenerateStream, Summary
from cityweaver.io.cityjson import write_stream
from cityweaver.io.inputs import open_buildings

_METHODS: dict[str, methods.Method] = {}  # options hash -> this worker process's method
_LOCK = threading.Lock()  # a worker with several threads loads the model once, too


def worker_method(task: UnitTask) -> tuple[methods.Method, bool]:
    """This worker's method for the task's options, and whether this call created it."""
    assert isinstance(task.payload, GenerateOptions)
    with _LOCK:
        method = _METHODS.get(task.digest)
        if method is not None:
            return method, False
        method = methods.create(task.payload)
        _METHODS[task.digest] = method
        return method, True


def generate_work(task: UnitTask, path: str, shard: Path, record: dict[str, Any]
                  ) -> dict[str, Any]:
    """Generate every building of one input into ``shard`` with the worker's method.

    The unit's chunks are numbered from 0 (:class:`GenerateStream`), so its seeds follow the
    unit alone: which worker runs it, and when, changes nothing in its bytes.
    """
    method, record["model_loaded"] = worker_method(task)
    options = task.payload
    gen = GenerateStream(open_buildings([path]), options, method)
    extent = Extent(gen)
    write_stream(extent, str(shard), seq=True)
    s = gen.summary
    return {"buildings": s.buildings, "epsg": gen.epsg, "extent": extent.value(),
            "generate": {"features": s.features, "buildings": s.buildings, "failed": s.failed,
                         "by_method": dict(s.by_method), "fallbacks": s.fallbacks,
                         "rounds": {str(k): v for k, v in s.rounds.items()},
                         "bmqi": [round(v, 6) for v in s.bmqi], "with_errors": s.with_errors,
                         "counters": dict(gen.counters)}}


def generate_summary(records: list[dict[str, Any]], seconds: float
                     ) -> tuple[Summary, dict[str, float]]:
    """generate's Summary and the method's counters, summed over units."""
    s = Summary(elapsed=seconds)
    counters: Counter[str] = Counter()
    for r in records:
        g = r.get("generate") or {}
        s.features += int(g.get("features", 0))
        s.buildings += int(g.get("buildings", 0))
        s.failed += int(g.get("failed", 0))
        s.by_method.update(g.get("by_method") or {})
        s.fallbacks += int(g.get("fallbacks", 0))
        s.rounds.update({int(k): v for k, v in (g.get("rounds") or {}).items()})
        s.bmqi.extend(float(x) for x in g.get("bmqi") or [])
        s.with_errors += int(g.get("with_errors", 0))
        counters.update(g.get("counters") or {})
    return s, dict(counters)


__all__ = ["generate_summary", "generate_work", "worker_method"]
