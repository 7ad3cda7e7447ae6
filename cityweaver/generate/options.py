"""Everything a generation run can choose, in one dataclass that is also the output's header.

:class:`GenerateOptions` is what the command line maps its options onto and what the library
takes. Written whole into the output's ``metadata.cw_generate`` (:meth:`GenerateOptions.header`)
and read back by :meth:`GenerateOptions.from_header`, it makes every output say how it was
made: the same options on the same input give the same bytes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from cityweaver.errors import InputError
from cityweaver.io.jsonable import jsonable
from cityweaver.io.names import shareable_name

MODELS = Path(__file__).resolve().parents[1] / "models"
DEFAULT_ROOF_MODEL = MODELS / "roof"  # --method model: the roof model
DEFAULT_MESH_MODEL = MODELS / "mesh"  # --method mesh: the paper's triangle-token model


@dataclass(frozen=True)
class RoofParams:
    """Choices of the procedural baseline (all exposed on the command line).

    ``max_area`` and ``max_corners``: above them a roof is flat (large or complex footprints
    are mostly flat-roofed in PLATEAU and elsewhere). ``min_eave``: the eave is kept at least
    this high (and at least ``min_eave_share`` of the height); the pitch is lowered if needed,
    and a roof flatter than ``min_pitch_deg`` is built flat.
    """

    pitch_deg: float = 30.0
    shape: str = "auto"
    max_area: float = 400.0
    max_corners: int = 8
    min_eave: float = 2.0
    min_eave_share: float = 0.5
    min_pitch_deg: float = 5.0
    gable_aspect: float = 1.3


@dataclass(frozen=True)
class GenerateOptions:
    """Everything the generate command can choose (the CLI maps its options onto this)."""

    method: str = "model"
    model: str | None = None          # checkpoint folder; None = the method's shipped one
    images: str | None = None         # folder of aerial tiles (the model's image input)
    zoom: int | None = None           # XYZ tile folders: the zoom read (None: the highest)
    max_rounds: int = 10
    patience: int = 1                 # rounds in a row without a closed candidate; 0 = off
    simplify: float = 1.0             # footprint corners within this many bins of a line: dropped
    candidates: int = 4
    bmqi_threshold: float = 0.95
    top_p: float = 0.95
    temperature: float = 1.0
    roof: RoofParams = field(default_factory=RoofParams)
    use_attributes: bool = True       # the model weighs the input's roof-type attributes
    replace_lods: bool = False
    drop_lods: tuple[str, ...] = ()   # lod prefixes dropped from the output ("2" = LoD2.x)
    chunk: int = 16
    seed: int | None = 0
    device: str = "cpu"               # "auto" = cuda when available
    max_faces: int = 200              # length cap of a generated sequence, in triangles
    threads: int | None = 1           # torch CPU threads (1 is fastest on a busy small machine)
    precision: str = "fp32"           # of the sampler's one-token steps (model.sample)
    jobs: int = 1                     # worker processes, each with its own model copy
    score: bool = True                # BMQI + validate every result (needed for model)

    @property
    def model_path(self) -> Path:
        """The checkpoint the method loads: ``model``, else the method's shipped one."""
        if self.model:
            return Path(self.model)
        return DEFAULT_MESH_MODEL if self.method == "mesh" else DEFAULT_ROOF_MODEL

    def header(self) -> dict[str, Any]:
        """Every field as plain JSON (``metadata.cw_generate`` of the output)."""
        head = dict(jsonable(asdict(self)))
        for key in ("images", "model"):  # no local folder names in shared files
            if head.get(key):
                head[key] = shareable_name(head[key])
        return head

    @classmethod
    def from_header(cls, header: dict[str, Any]) -> GenerateOptions:
        """The options an output was made with, from its ``metadata.cw_generate``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(header) - names)
        if unknown:
            raise InputError(f"cw_generate has unknown options {', '.join(unknown)}")
        values = dict(header)
        if "roof" in values:
            values["roof"] = RoofParams(**values["roof"])
        if "drop_lods" in values:
            values["drop_lods"] = tuple(values["drop_lods"])
        return cls(**values)


__all__ = ["DEFAULT_MESH_MODEL", "DEFAULT_ROOF_MODEL", "GenerateOptions", "RoofParams"]
