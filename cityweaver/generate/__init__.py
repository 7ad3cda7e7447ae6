"""``cityweaver generate``: a LoD2.0 solid for every building of a stream (paper §3.2.3).

For each Building / BuildingPart the footprint, ground and height are read from the input
(:mod:`.targets`), then the chosen method (:mod:`.methods`: one registry line each) builds the
solid: ``model``, the recurrent BMQI-guided loop (:mod:`.loop`, the model in :mod:`.runner`,
its candidates in :mod:`.candidates`); ``procedural``, hip / gable / flat roofs from the
straight skeleton; ``lod1``, plain extrusion (both in :mod:`.baselines`). Every solid is scored
(:mod:`.scoring`); chunks of buildings go through :mod:`.chunks`, in worker processes with
``jobs`` (:mod:`.workers`); :mod:`.stream` is the entry point, :mod:`.options` every choice.
"""

from cityweaver.generate.methods import METHODS, ModelUnavailable
from cityweaver.generate.options import (
    DEFAULT_MESH_MODEL,
    DEFAULT_ROOF_MODEL,
    GenerateOptions,
    RoofParams,
)
from cityweaver.generate.stream import GenerateStream, generate_stream

__all__ = ["DEFAULT_MESH_MODEL", "DEFAULT_ROOF_MODEL", "METHODS", "GenerateOptions",
           "GenerateStream", "ModelUnavailable", "RoofParams", "generate_stream"]
