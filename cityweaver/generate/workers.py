"""`cityweaver generate --jobs N`: chunks of buildings generated in N worker processes.

Sampling is one core's work per chunk (the model runs with one thread: on small machines
intra-op threads cost more than they give), so a city goes about N times faster on N cores.
Each worker loads its own copy of the model once. Chunks go out in input order and come back
in input order, at most ``2 * N`` in flight, so memory stays flat however large the city.
Features and results cross between processes by multiprocessing's own pickling of our
in-memory objects; nothing is ever unpickled from a file.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from cityweaver.generate import (
    ChunkResult,
    GenerateOptions,
    Generator,
    ModelRunner,
    _device,
    process_chunk,
    warn_stderr,
)

_GENERATOR: Generator | None = None  # the worker process's own generator
_QUIET = False


def _init(options: GenerateOptions, model: str | None, images: str | None, seed: int | None,
          quiet: bool) -> None:
    """Worker start: load the model (the parent already checked that it loads)."""
    global _GENERATOR, _QUIET
    runner = None
    if options.method == "model" and model is not None:
        runner = ModelRunner(Path(model), Path(images) if images else None, _device(options.device),
                             seed, options.threads)
    _GENERATOR, _QUIET = Generator(options, runner), quiet


def _warn(msg: str) -> None:
    if not _QUIET:
        warn_stderr(msg)


def _run(index: int, chunk: list, epsg: int | None) -> ChunkResult:
    assert _GENERATOR is not None, "worker not initialised"
    return process_chunk(_GENERATOR, chunk, index, epsg, _warn)


def map_chunks(chunks: Iterable[tuple[int, list]], epsg: Callable[[], int | None],
               options: GenerateOptions, runner: ModelRunner | None,
               quiet: bool = False) -> Iterator[ChunkResult]:
    """Process ``(index, features)`` chunks in ``options.jobs`` workers, results in order.

    ``epsg`` is asked once the first chunk has been read (the source knows its CRS then).
    """
    model = str(runner.model_path) if runner is not None else None
    images = str(runner.images_path) if runner is not None and runner.images_path else None
    seed = runner.seed if runner is not None else None
    ctx = mp.get_context("spawn")  # no fork of a process that has torch loaded
    with ctx.Pool(options.jobs, initializer=_init,
                  initargs=(options, model, images, seed, quiet)) as pool:
        pending: deque[Any] = deque()
        for index, chunk in chunks:
            pending.append(pool.apply_async(_run, (index, chunk, epsg())))
            if len(pending) >= 2 * options.jobs:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()
