"""`cityweaver generate --jobs N`: chunks of buildings generated in N worker processes.

Sampling is one core's work per chunk (the model runs with one thread: on small machines
intra-op threads cost more than they give), so a city goes about N times faster on N cores.
Each worker sets up its own method once (the model method loads its own copy of the model).
Chunks go out in input order and come back in input order, at most ``2 * N`` in flight, so
memory stays flat however large the city. Features and results cross between processes by
multiprocessing's own pickling of our in-memory objects; nothing is ever unpickled from a
file.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.pool import AsyncResult

from cityweaver import log
from cityweaver.generate import methods
from cityweaver.generate.chunks import ChunkResult, process_chunk
from cityweaver.generate.options import GenerateOptions
from cityweaver.io.features import Feature

_METHOD: methods.Method | None = None  # the worker process's own method


def _init(options: GenerateOptions, quiet: bool) -> None:
    """Worker start: set up the method (the parent already checked that it loads)."""
    global _METHOD
    log.set_quiet(quiet)
    _METHOD = methods.create(options)


def _run(index: int, chunk: list[Feature], epsg: int | None) -> ChunkResult:
    assert _METHOD is not None, "worker not initialised"
    return process_chunk(_METHOD, chunk, index, epsg)


def map_chunks(chunks: Iterable[tuple[int, list[Feature]]], epsg: Callable[[], int | None],
               options: GenerateOptions) -> Iterator[ChunkResult]:
    """Process ``(index, features)`` chunks in ``options.jobs`` workers, results in order.

    ``epsg`` is asked once the first chunk has been read (the source knows its CRS then).
    """
    ctx = mp.get_context("spawn")  # no fork of a process that has torch loaded
    with ctx.Pool(options.jobs, initializer=_init, initargs=(options, log.is_quiet())) as pool:
        pending: deque[AsyncResult[ChunkResult]] = deque()
        for index, chunk in chunks:
            pending.append(pool.apply_async(_run, (index, chunk, epsg())))
            if len(pending) >= 2 * options.jobs:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()


__all__ = ["map_chunks"]
