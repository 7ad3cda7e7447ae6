"""The generation methods: one registry line per method, one module per method.

A method turns a chunk of :class:`~cityweaver.geometry.targets.BuildingInput` into one
:class:`~cityweaver.generate.scoring.Outcome` each. To add one, write a module with a
:class:`Method` subclass and add its line to :data:`REGISTRY`; the command line's
``--method`` choices, the library's checks and the ``--jobs`` workers all read the registry.

Method modules are imported when a method is created, not before: the model's pulls in torch,
which ``--method procedural`` and ``cityweaver generate --help`` should not pay for.
"""

from __future__ import annotations

import importlib
from typing import Any

from cityweaver.errors import InputError
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.scoring import Outcome
from cityweaver.geometry.targets import BuildingInput

REGISTRY: dict[str, str] = {  # name → "module:class"
    "model": "cityweaver.generate.roofs:RoofMethod",
    "mesh": "cityweaver.generate.loop:MeshMethod",
    "procedural": "cityweaver.generate.baselines:ProceduralMethod",
    "lod1": "cityweaver.generate.baselines:LoD1Method",
}
METHODS = tuple(REGISTRY)


class ModelUnavailable(InputError):
    """A method's model (or its sampler/tokenizer) cannot be used; the message says why."""


class Method:
    """A way to build the solids of a chunk of buildings (subclass per method)."""

    name = ""

    def __init__(self, options: GenerateOptions) -> None:
        self.options = options

    def run(self, inputs: list[BuildingInput], epsg: int | None, chunk: int) -> list[Outcome]:
        """One outcome per input; ``chunk`` is the chunk's index in the run (seeds follow it)."""
        raise NotImplementedError

    def counters(self) -> dict[str, float]:
        """Running totals for the summary (summed over chunks and worker processes)."""
        return {}

    def metadata(self) -> dict[str, Any]:
        """What the output header says about the method (e.g. ``cw_model``)."""
        return {}

    def summary_lines(self, counters: dict[str, float]) -> list[str]:
        """Lines the stderr summary adds for this method, from the run's summed counters."""
        return []


def create(options: GenerateOptions) -> Method:
    """The method ``options.method`` names, set up (a model method loads its checkpoint)."""
    target = REGISTRY.get(options.method)
    if target is None:
        raise InputError(f"unknown method {options.method!r} (choose {', '.join(METHODS)})")
    module, cls = target.split(":")
    method: Method = getattr(importlib.import_module(module), cls)(options)
    return method


__all__ = ["METHODS", "REGISTRY", "Method", "ModelUnavailable", "create"]
