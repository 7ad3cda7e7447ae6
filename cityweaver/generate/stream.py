"""``cityweaver generate``'s library entry point: a feature stream with LoD2.0 solids added.

Features stream through in chunks (``chunk`` buildings at a time, :mod:`.chunks`), in this
process or in ``jobs`` worker processes (:mod:`.workers`), so memory stays flat in the number
of buildings. The output keeps every input attribute and LoD unless ``replace_lods``; its
header gets ``cw_generate`` (every option, :class:`~.options.GenerateOptions`), the method's
own metadata (``cw_model``) and ``cw_bmqi_definition``.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.errors import InputError
from cityweaver.generate import methods
from cityweaver.generate.chunks import ChunkResult, process_chunk
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.scoring import Outcome
from cityweaver.generate.workers import map_chunks
from cityweaver.geo.crs import is_geographic
from cityweaver.io.features import Feature
from cityweaver.io.jsonable import jsonable
from cityweaver.quality import bmqi

BMQI_BINS = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0000001)


@dataclass
class Summary:
    """Counts for the stderr summary and the bench."""

    features: int = 0
    buildings: int = 0
    failed: int = 0
    by_method: Counter = field(default_factory=Counter)
    fallbacks: int = 0
    rounds: Counter = field(default_factory=Counter)
    bmqi: list[float] = field(default_factory=list)
    with_errors: int = 0
    records: list[tuple[str, float | None, int]] = field(default_factory=list)
    started: float = field(default_factory=time.perf_counter)
    elapsed: float = 0.0

    def add(self, o: Outcome) -> None:
        self.buildings += 1
        self.by_method[o.method] += 1
        self.fallbacks += int(o.fallback)
        self.rounds[o.rounds] += 1
        value = float(o.bmqi.bmqi) if o.bmqi is not None else None
        if value is not None:
            self.bmqi.append(value)
        self.with_errors += int(bool(o.errors))
        self.records.append((o.method + ("-fallback" if o.fallback else ""), value, len(o.errors)))

    def text(self) -> str:
        """The human summary printed on stderr."""
        t = max(self.elapsed, 1e-9)
        head = (f"generate: {self.buildings} buildings in {self.features} features, "
                f"{self.failed} failed, {t:.1f} s, {self.buildings / t:.1f} buildings/s")
        lines = [head,
                 "  by method: " + ", ".join(f"{k} {v}" for k, v in sorted(self.by_method.items()))
                 + (f" (of which {self.fallbacks} model fallbacks)" if self.fallbacks else "")]
        if self.rounds and any(k for k in self.rounds):
            lines.append("  rounds: " + ", ".join(f"{k}: {v}"
                                                  for k, v in sorted(self.rounds.items())))
        if self.bmqi:
            h, _ = np.histogram(self.bmqi, bins=BMQI_BINS)
            edges = ["<0.5", "0.5-0.7", "0.7-0.8", "0.8-0.9", "0.9-0.95", ">=0.95"]
            lines.append(f"  BMQI: mean {np.mean(self.bmqi):.3f}, "
                         f"median {np.median(self.bmqi):.3f}; "
                         + ", ".join(f"{e}: {n}" for e, n in zip(edges, h, strict=True)))
        lines.append(f"  with validator errors: {self.with_errors}")
        return "\n".join(lines)


class GenerateStream:
    """A FeatureStream: the input's features, each with generated LoD2.0 solids added."""

    def __init__(self, stream: Iterable[Feature], options: GenerateOptions,
                 method: methods.Method):
        self.source = stream
        self.options = options
        self.method = method
        self.summary = Summary()
        self.counters: Counter[str] = Counter()  # the method's, summed over the chunks
        self.metadata: dict[str, Any] = {}

    @property
    def epsg(self) -> int | None:
        return getattr(self.source, "epsg", None)

    def summary_text(self) -> str:
        """The stderr summary, with the method's own lines (the model's sampling figures)."""
        lines = [self.summary.text(), *self.method.summary_lines(dict(self.counters))]
        return "\n".join(lines)

    @property
    def stats(self) -> dict[str, Any]:
        return {"buildings": self.summary.buildings, "failed": self.summary.failed}

    def __iter__(self) -> Iterator[Feature]:
        results: Iterable[ChunkResult]
        if self.options.jobs > 1:
            results = map_chunks(self._chunks(), lambda: self.epsg, self.options)
        else:
            results = (process_chunk(self.method, chunk, i, self.epsg)
                       for i, chunk in self._chunks())
        for res in results:
            self._absorb(res)
            yield from res.features
        self.summary.elapsed = time.perf_counter() - self.summary.started

    def _chunks(self) -> Iterator[tuple[int, list[Feature]]]:
        """(index, features) in input order; the CRS is checked on the first feature.

        A chunk never spans two input files (the source's ``current_source``), and ``index``
        counts the chunks of the file, from 0: a file's buildings and seeds are the same
        whatever other files the run reads, and a cluster job, one file per unit, writes
        the bytes a single run writes (batched network passes differ in the last bits with
        the batch's make-up)."""
        chunk: list[Feature] = []
        index = 0
        source: Any = None
        checked = False
        for feature in self.source:
            if not checked:
                self._check_crs()
                checked = True
            here = getattr(self.source, "current_source", None)
            if here != source:
                if chunk:
                    yield index, chunk
                chunk, index, source = [], 0, here
            chunk.append(feature)
            if len(chunk) >= self.options.chunk:
                yield index, chunk
                index, chunk = index + 1, []
        if chunk:
            yield index, chunk

    def _absorb(self, res: ChunkResult) -> None:
        """Add one processed chunk's counts to the summary."""
        self.summary.features += res.features_seen
        self.summary.failed += res.failed
        for o in res.outcomes:
            self.summary.add(o)
        self.counters.update(res.counters)

    def _check_crs(self) -> None:
        if not self.metadata:
            self.metadata = {**getattr(self.source, "metadata", {}), **self._metadata()}
        epsg = self.epsg
        if is_geographic(epsg):
            raise InputError(f"EPSG:{epsg} is geographic (degrees); generate needs metres: "
                             "import with the default --crs auto")

    def _metadata(self) -> dict[str, Any]:
        return {"cw_generate": self.options.header(), **self.method.metadata(),
                "cw_bmqi_definition": jsonable(bmqi.CONSTANTS)}


def generate_stream(stream: Iterable[Feature], images: str | Path | None = None,
                    method: str | None = None, model: str | Path | None = None,
                    options: GenerateOptions | None = None) -> GenerateStream:
    """The library entry point (docs/ARCHITECTURE.md): a stream of features with LoD2.0 added.

    ``method``, ``images`` and ``model`` (default: the method's shipped model,
    ``cityweaver/models/roof/`` or ``cityweaver/models/mesh/``) override the fields of
    ``options`` of the same name; the caller's options object is never changed.
    ``method="model"`` or ``"mesh"`` raises :class:`~.methods.ModelUnavailable` when the
    model cannot be loaded; callers decide whether to fall back.
    """
    options = options or GenerateOptions()
    changes: dict[str, Any] = {}
    if method is not None:
        changes["method"] = method
    if images is not None:
        changes["images"] = str(images)
    if model is not None:
        changes["model"] = str(model)
    options = replace(options, **changes)
    return GenerateStream(stream, options, methods.create(options))


__all__ = ["GenerateStream", "Summary", "generate_stream"]
