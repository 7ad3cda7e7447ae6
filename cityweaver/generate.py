"""``cityweaver generate``: a LoD2.0 solid for every building of a stream (paper §3.2.3).

For each Building / BuildingPart the footprint, ground and height are read from the input
(:mod:`cityweaver.generate_inputs`), then one of three methods builds the solid:

- ``model``: the recurrent BMQI-guided loop. Each round samples ``candidates`` sequences per
  building (many buildings in one batch), decodes them to metres at the building's place,
  snaps the floor to the footprint, merges coplanar triangles, and scores every candidate
  with BMQI and the LoD2.0 validator; a building is done at its first candidate with
  BMQI >= threshold and no validator error, else the best candidate after ``max_rounds`` is
  kept, and if no round produced a closed solid at all the procedural baseline is used and
  recorded (``cw_method = "procedural"``, ``cw_fallback = true``).
- ``procedural``: hip / gable / flat roofs from the straight skeleton (:mod:`cityweaver.procedural`).
- ``lod1``: plain extrusion.

Features stream through in chunks (``chunk`` buildings at a time) so memory stays flat in the
number of buildings. The output keeps every input attribute and LoD unless ``replace_lods``.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.cityjson.model import Feature
from cityweaver.errors import InputError
from cityweaver.generate_inputs import BuildingInput, building_input, generation_targets
from cityweaver.geometry_out import (
    Shell,
    compact,
    fix_t_junctions,
    is_closed,
    shell_from_triangles,
    snap_to_footprint,
    solid_geometry,
)
from cityweaver.procedural import (
    FootprintError,
    RoofParams,
    clean_footprint,
    lod1_shell,
    procedural_shell,
)

METHODS = ("model", "procedural", "lod1")
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default"
BMQI_BINS = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0000001)


@dataclass
class GenerateOptions:
    """Everything the generate command can choose (the CLI maps its options onto this)."""

    method: str = "model"
    max_rounds: int = 10
    candidates: int = 4
    bmqi_threshold: float = 0.95
    top_p: float = 0.95
    temperature: float = 1.0
    roof: RoofParams = field(default_factory=RoofParams)
    replace_lods: bool = False
    drop_lods: tuple[str, ...] = ()   # lod prefixes dropped from the output ("2" = LoD2.x)
    chunk: int = 16
    seed: int | None = 0
    score: bool = True                # BMQI + validate every result (needed for model)


@dataclass
class Outcome:
    """What one object got: its shell (or why none), method, rounds and scores."""

    shell: Shell | None
    method: str
    rounds: int = 0
    bmqi: Any = None            # BMQIResult or None when BMQI is unavailable
    errors: list[int] = field(default_factory=list)
    fallback: bool = False
    message: str | None = None


# --- quality (H2's modules; optional until they land) --------------------------------------

class Scorer:
    """BMQI + validator over a shell; degrades to "not scored" if the modules are missing."""

    def __init__(self) -> None:
        self.error: str | None = None
        try:
            from cityweaver.geometry import mesh_from_geometry
            from cityweaver.quality import bmqi
        except ImportError as e:  # quality lands after generate; say so in the summary
            self.mesh_from_geometry, self.bmqi = None, None
            self.error = f"BMQI unavailable ({e})"
        else:
            self.mesh_from_geometry, self.bmqi = mesh_from_geometry, bmqi
        try:
            from cityweaver.quality.validate import validate_feature
        except ImportError:
            validate_feature = None
        self.validate_feature = validate_feature

    @property
    def available(self) -> bool:
        return self.bmqi is not None

    def score(self, shell: Shell, footprint: Any, oid: str = "x") -> tuple[Any, list[int]]:
        """(BMQIResult | None, validator error codes) of the solid the shell makes."""
        geom = solid_geometry(shell)
        result = None
        if self.bmqi is not None:
            mesh = self.mesh_from_geometry(geom, shell.vertices)
            result = self.bmqi.score(mesh, footprint=footprint)
        errors = [] if is_closed(shell) else [302]
        if self.validate_feature is not None:
            feat = Feature(oid, {oid: {"type": "Building", "geometry": [geom]}}, shell.vertices)
            report = self.validate_feature(feat)
            errors = sorted({int(_code(e)) for e in getattr(report, "errors", []) or []})
        return result, errors


def _code(error: Any) -> int:
    """An error's integer code, whether the validator gives dicts, objects or ints."""
    if isinstance(error, dict):
        return int(error.get("code", 0))
    return int(getattr(error, "code", error))


# --- the model path ------------------------------------------------------------------------

class ModelUnavailable(InputError):
    """The model (or its sampler/tokenizer) cannot be used; the message says why."""


def model_identity(path: Path) -> dict[str, str]:
    """Name and sha256 (first 16 hex) of a checkpoint, for the output metadata."""
    weights = path / "model.safetensors" if path.is_dir() else path
    digest = hashlib.sha256()
    with open(weights, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"name": path.name if path.is_dir() else path.stem, "sha256": digest.hexdigest()[:16]}


class ModelRunner:
    """Loads our checkpoint, tokenizer and sampler; turns prompts into candidate triangles."""

    def __init__(self, model_path: Path, images: Path | None = None, device: str = "cpu"):
        model_path = Path(model_path)
        if not model_path.exists():
            raise ModelUnavailable(f"no model at {model_path} (train one with `cityweaver "
                                   "train`, or use --method procedural)")
        try:
            from cityweaver.model.checkpoint import load_model
            from cityweaver.model.sample import sample
            from cityweaver.model.tokenizer import MeshTokenizer
        except ImportError as e:
            raise ModelUnavailable(f"the model code is not available ({e}); "
                                   "use --method procedural") from e
        try:
            self.model = load_model(model_path)
        except InputError:
            raise
        except Exception as e:  # a file that is not ours: say so in one line
            raise ModelUnavailable(f"not a cityweaver model ({type(e).__name__}: {e})",
                                   str(model_path)) from e
        self.sample_fn = sample
        cfg = getattr(self.model, "config", None)
        bins = getattr(cfg, "bins", 128) if cfg is not None else 128
        mode = getattr(cfg, "vocab_mode", "axis") if cfg is not None else "axis"
        self.tokenizer = MeshTokenizer(bins=bins, mode=mode)
        self.identity = model_identity(model_path)
        self.images = _open_images(images) if images else None
        self.device = device
        self.tokens_generated = 0

    def crops(self, feature_epsg: int | None, inputs: list[BuildingInput]) -> list[Any]:
        """One image crop per building, or None where there is none (the model's "no image")."""
        if self.images is None:
            return [None] * len(inputs)
        out = []
        for b in inputs:
            try:
                out.append(self.images.crop(b.footprint, epsg=feature_epsg))
            except Exception as e:  # noqa: BLE001 - a bad tile must not stop the city
                print(f"cityweaver: warning: {b.object_id}: image: {e}", file=sys.stderr)
                out.append(None)
        return out

    def round(self, inputs: list[BuildingInput], images: list[Any], options: GenerateOptions,
              ) -> list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
        """One sampling round: per building, ``candidates`` (vertices, faces, face_type)."""
        prompts, boxes = [], []
        for b in inputs:
            ids, box = self.tokenizer.encode_prompt(b.footprint, b.ground_z, b.height)
            prompts.append(ids)
            boxes.append(box)
        seqs = self.sample_fn(self.model, prompts, images, n_candidates=options.candidates,
                              top_p=options.top_p, temperature=options.temperature)
        out = []
        for k, box in enumerate(boxes):
            cands = []
            for ids in _candidates_of(seqs, k, options.candidates):
                self.tokens_generated += len(ids)
                try:
                    cands.append(_as_triangles(self.tokenizer.decode(ids, box)))
                except Exception:  # noqa: BLE001, S112 - an undecodable sequence is a failed candidate
                    continue
            out.append(cands)
        return out


def _open_images(path: Path) -> Any:
    try:
        from cityweaver.imagery import open_tiles
    except ImportError as e:
        raise InputError(f"imagery support is not available ({e})", str(path)) from e
    return open_tiles(path)


def _candidates_of(seqs: Any, k: int, n: int) -> list[Any]:
    """Candidates of prompt k, whether the sampler returns nested lists or a flat batch."""
    if len(seqs) and isinstance(seqs[0], (list, tuple)) and seqs[0] and \
            isinstance(seqs[0][0], (list, tuple, np.ndarray)):
        return list(seqs[k])
    return list(seqs[k * n:(k + 1) * n])


def _as_triangles(decoded: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, face_type) from whatever decode returns (BuildingMesh or tuple)."""
    if hasattr(decoded, "faces"):
        return (np.asarray(decoded.vertices), np.asarray(decoded.faces),
                np.asarray(decoded.face_type))
    v, f, t = decoded[:3]
    return np.asarray(v), np.asarray(f), np.asarray(t)


def shell_from_candidate(cand: tuple[np.ndarray, np.ndarray, np.ndarray], b: BuildingInput,
                         step: float) -> Shell:
    """Decoded triangles → snapped, welded, merged, T-fixed shell."""
    v, f, t = cand
    ring = np.asarray(clean_footprint(b.footprint).exterior.coords)[:-1]
    v = snap_to_footprint(v, ring, b.ground_z, xy_tol=step, z_tol=step)
    return fix_t_junctions(compact(shell_from_triangles(v, f, t)))


# --- the loop ------------------------------------------------------------------------------

class Generator:
    """Turns BuildingInputs into Outcomes with the chosen method."""

    def __init__(self, options: GenerateOptions, runner: ModelRunner | None = None,
                 scorer: Scorer | None = None):
        self.options = options
        self.runner = runner
        self.scorer = scorer or Scorer()

    def baseline(self, b: BuildingInput, method: str) -> Outcome:
        """Procedural or LoD1 solid, scored."""
        try:
            if method == "lod1":
                shell = lod1_shell(b.footprint, b.ground_z, b.height)
            else:
                shell, _ = procedural_shell(b.footprint, b.ground_z, b.height, self.options.roof)
        except FootprintError as e:
            return Outcome(None, method, message=str(e))
        out = Outcome(shell, method, rounds=0)
        if self.options.score:
            out.bmqi, out.errors = self._safe_score(shell, b)
        return out

    def _safe_score(self, shell: Shell, b: BuildingInput) -> tuple[Any, list[int]]:
        try:
            return self.scorer.score(shell, clean_footprint(b.footprint), b.object_id)
        except Exception as e:  # noqa: BLE001 - a scorer bug must not lose the building
            print(f"cityweaver: warning: {b.object_id}: scoring failed: {e}", file=sys.stderr)
            return None, [] if is_closed(shell) else [302]

    def run(self, inputs: list[BuildingInput], epsg: int | None) -> list[Outcome]:
        """Outcomes for a chunk of usable buildings."""
        if self.options.method != "model" or self.runner is None:
            return [self.baseline(b, self.options.method) for b in inputs]
        return self._model_loop(inputs, epsg)

    def _model_loop(self, inputs: list[BuildingInput], epsg: int | None) -> list[Outcome]:
        opts = self.options
        images = self.runner.crops(epsg, inputs)
        best: list[Outcome | None] = [None] * len(inputs)
        done = np.zeros(len(inputs), dtype=bool)
        for rnd in range(1, opts.max_rounds + 1):
            todo = np.flatnonzero(~done)
            if not len(todo):
                break
            try:
                cands = self.runner.round([inputs[i] for i in todo], [images[i] for i in todo], opts)
            except Exception as e:  # noqa: BLE001 - the fallback below still builds every building
                print(f"cityweaver: warning: sampling failed in round {rnd}: {e}", file=sys.stderr)
                break
            for i, cs in zip(todo, cands):
                done[i] = self._take_best(inputs[i], cs, rnd, best, i)
        return [self._finish(b, o) for b, o in zip(inputs, best)]

    def _take_best(self, b: BuildingInput, cands: list, rnd: int, best: list, i: int) -> bool:
        """Score a round's candidates for one building; True when one passes."""
        step = self._quantum(b)
        for cand in cands:
            try:
                shell = shell_from_candidate(cand, b, step)
            except Exception:  # noqa: BLE001, S112 - a broken candidate is just a failed one
                continue
            if len(shell.polygons) < 4:
                continue
            result, errors = self._safe_score(shell, b)
            value = getattr(result, "bmqi", 0.0) if result is not None else 0.0
            current = best[i]
            cur_value = getattr(current.bmqi, "bmqi", -1.0) if current and current.bmqi else -1.0
            if current is None or (not errors, value) > (not current.errors, cur_value):
                best[i] = Outcome(shell, "model", rnd, result, errors)
            if not errors and value >= self.options.bmqi_threshold:
                best[i].rounds = rnd
                return True
        if best[i] is not None:
            best[i].rounds = rnd
        return False

    def _quantum(self, b: BuildingInput) -> float:
        """Size of one coordinate bin at this building (the snapping tolerance)."""
        x0, y0, x1, y1 = b.footprint.bounds
        span = max(x1 - x0, y1 - y0, b.height or 0.0)
        bins = getattr(self.runner.tokenizer, "bins", 128)
        return 1.1 * span / (0.95 * bins)

    def _finish(self, b: BuildingInput, o: Outcome | None) -> Outcome:
        """Keep the model's best closed solid; otherwise the procedural fallback, recorded."""
        if o is not None and o.shell is not None and 302 not in o.errors:
            return o
        fb = self.baseline(b, "procedural")
        fb.fallback, fb.rounds = True, self.options.max_rounds
        return fb


# --- attaching results ---------------------------------------------------------------------

def attach(feature: Feature, oid: str, outcome: Outcome, options: GenerateOptions) -> Feature:
    """Add the outcome's lod "2.0" Solid and cw_* attributes to object ``oid`` (in place)."""
    obj = dict(feature.city_objects[oid])
    geoms = [g for g in obj.get("geometry") or [] if str(g.get("lod")) != "2.0"]
    if options.replace_lods:
        geoms = []
    base = len(feature.vertices)
    geoms.append(solid_geometry(outcome.shell, offset=base))
    obj["geometry"] = geoms
    obj["attributes"] = {**(obj.get("attributes") or {}), **cw_attributes(outcome)}
    feature.city_objects[oid] = obj
    feature.vertices = np.vstack([feature.vertices.reshape(-1, 3), outcome.shell.vertices])
    return feature


def cw_attributes(o: Outcome) -> dict[str, Any]:
    """The per-building cw_* attributes (DESIGN.md); null where BMQI was not computed."""
    r = o.bmqi

    def val(name: str) -> float | None:
        x = getattr(r, name, None) if r is not None else None
        return round(float(x), 4) if x is not None and math.isfinite(float(x)) else None

    out = {"cw_method": o.method, "cw_rounds": int(o.rounds), "cw_bmqi": val("bmqi"),
           "cw_r_aa": val("r_aa"), "cw_r_fv": val("r_fv"), "cw_r_oe": val("r_oe"),
           "cw_errors": [int(e) for e in o.errors]}
    if o.fallback:
        out["cw_fallback"] = True
    return out


def drop_lods(feature: Feature, prefixes: tuple[str, ...]) -> None:
    """Remove geometries whose lod starts with one of ``prefixes`` (e.g. strip LoD2 inputs)."""
    if not prefixes:
        return
    for oid, obj in feature.city_objects.items():
        geoms = obj.get("geometry")
        if geoms:
            keep = [g for g in geoms if not str(g.get("lod", "")).startswith(prefixes)]
            feature.city_objects[oid] = {**obj, "geometry": keep}


# --- the stream ----------------------------------------------------------------------------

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
    problems: list[str] = field(default_factory=list)
    started: float = field(default_factory=time.perf_counter)
    elapsed: float = 0.0

    def add(self, o: Outcome) -> None:
        self.buildings += 1
        self.by_method[o.method] += 1
        self.fallbacks += int(o.fallback)
        self.rounds[o.rounds] += 1
        if o.bmqi is not None:
            self.bmqi.append(float(o.bmqi.bmqi))
        self.with_errors += int(bool(o.errors))

    def text(self, images: bool | None = None, scored: str | None = None) -> str:
        """The human summary printed on stderr."""
        t = max(self.elapsed, 1e-9)
        head = (f"generate: {self.buildings} buildings in {self.features} features, "
                f"{self.failed} failed, {t:.1f} s, {self.buildings / t:.1f} buildings/s")
        lines = [head,
                 "  by method: " + ", ".join(f"{k} {v}" for k, v in sorted(self.by_method.items()))
                 + (f" (of which {self.fallbacks} model fallbacks)" if self.fallbacks else "")]
        if self.rounds and any(k for k in self.rounds):
            lines.append("  rounds: " + ", ".join(f"{k}: {v}" for k, v in sorted(self.rounds.items())))
        if self.bmqi:
            h, _ = np.histogram(self.bmqi, bins=BMQI_BINS)
            edges = ["<0.5", "0.5-0.7", "0.7-0.8", "0.8-0.9", "0.9-0.95", ">=0.95"]
            lines.append(f"  BMQI: mean {np.mean(self.bmqi):.3f}, median {np.median(self.bmqi):.3f}; "
                         + ", ".join(f"{e}: {n}" for e, n in zip(edges, h)))
        elif scored:
            lines.append(f"  {scored}")
        lines.append(f"  with validator errors: {self.with_errors}")
        if images is False:
            lines.append("  no --images: the model's no-image input was used")
        return "\n".join(lines)


class GenerateStream:
    """A FeatureStream: the input's features, each with generated LoD2.0 solids added."""

    def __init__(self, stream: Any, options: GenerateOptions, runner: ModelRunner | None = None,
                 warn: Any = None):
        self.source = stream
        self.options = options
        self.runner = runner
        self.generator = Generator(options, runner)
        self.summary = Summary()
        self.metadata: dict[str, Any] = {}
        self.warn = warn or (lambda msg: print(f"cityweaver: warning: {msg}", file=sys.stderr))

    @property
    def epsg(self) -> int | None:
        return getattr(self.source, "epsg", None)

    @property
    def stats(self) -> dict[str, Any]:
        return {"buildings": self.summary.buildings, "failed": self.summary.failed}

    def __iter__(self) -> Iterator[Feature]:
        chunk: list[Feature] = []
        for feature in self.source:
            if not chunk:
                self._check_crs()
            chunk.append(feature)
            if len(chunk) >= self.options.chunk:
                yield from self._process(chunk)
                chunk = []
        if chunk:
            yield from self._process(chunk)
        self.summary.elapsed = time.perf_counter() - self.summary.started

    def _check_crs(self) -> None:
        if not self.metadata:
            self.metadata = {**getattr(self.source, "metadata", {}), **self._metadata()}
        epsg = self.epsg
        if epsg is not None and _is_geographic(epsg):
            raise InputError(f"EPSG:{epsg} is geographic (degrees); generate needs metres: "
                             "import with the default --crs auto")

    def _metadata(self) -> dict[str, Any]:
        meta: dict[str, Any] = {"cw_generate": {
            "method": self.options.method, "max_rounds": self.options.max_rounds,
            "candidates": self.options.candidates, "bmqi_threshold": self.options.bmqi_threshold,
            "top_p": self.options.top_p, "temperature": self.options.temperature,
            "roof": asdict(self.options.roof)}}
        if self.runner is not None:
            meta["cw_model"] = self.runner.identity
        bmqi_mod = self.generator.scorer.bmqi
        if bmqi_mod is not None and hasattr(bmqi_mod, "CONSTANTS"):
            meta["cw_bmqi_definition"] = _jsonable(bmqi_mod.CONSTANTS)
        return meta

    def _process(self, chunk: list[Feature]) -> Iterator[Feature]:
        jobs: list[tuple[Feature, BuildingInput]] = []
        for feature in chunk:
            self.summary.features += 1
            for oid in generation_targets(feature):
                b = building_input(feature, oid)
                for w in b.warnings:
                    self.warn(f"{oid}: {w}")
                if b.problem:
                    self.summary.failed += 1
                    self.warn(f"{oid}: {b.problem}; passed through unchanged")
                    continue
                jobs.append((feature, b))
        outcomes = self.generator.run([b for _, b in jobs], self.epsg)
        for (feature, b), o in zip(jobs, outcomes):
            if o.shell is None:
                self.summary.failed += 1
                self.warn(f"{b.object_id}: {o.message}; passed through unchanged")
                continue
            attach(feature, b.object_id, o, self.options)
            self.summary.add(o)
        for feature in chunk:
            drop_lods(feature, self.options.drop_lods)
            yield feature


def _is_geographic(epsg: int) -> bool:
    return epsg in (4326, 4612, 6668, 6697, 4979, 4019)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x if isinstance(x, (str, int, float, bool)) or x is None else str(x)


def generate_stream(stream: Iterable[Feature], images: str | Path | None = None,
                    method: str = "model", model: str | Path | None = None,
                    options: GenerateOptions | None = None) -> GenerateStream:
    """The library entry point (docs/ARCHITECTURE.md): a stream of features with LoD2.0 added.

    ``method="model"`` loads ``model`` (default: the shipped ``cityweaver/models/default/``)
    and raises :class:`ModelUnavailable` when it cannot; callers decide whether to fall back.
    """
    options = options or GenerateOptions()
    options.method = method
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (choose {', '.join(METHODS)})")
    runner = None
    if method == "model":
        runner = ModelRunner(Path(model) if model else DEFAULT_MODEL,
                             Path(images) if images else None)
    return GenerateStream(stream, options, runner)
