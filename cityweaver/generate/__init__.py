"""``cityweaver generate``: a LoD2.0 solid for every building of a stream (paper §3.2.3).

For each Building / BuildingPart the footprint, ground and height are read from the input
(:mod:`cityweaver.generate.targets`), then one of three methods builds the solid:

- ``model``: the recurrent BMQI-guided loop. Each round samples ``candidates`` sequences per
  building (many buildings in one batch), decodes them to metres at the building's place,
  snaps the floor to the footprint, merges coplanar triangles, and scores every candidate
  with BMQI and the LoD2.0 validator; a building is done at its first candidate with
  BMQI >= threshold and no validator error, else the best candidate after ``max_rounds`` is
  kept, and if no round produced a closed solid at all the procedural baseline is used and
  recorded (``cw_method = "procedural"``, ``cw_fallback = true``). A building none of whose
  candidates closed a solid in ``patience`` rounds in a row is given up to that fallback
  early: the model has not learned it, and more draws rarely change that (on 40 validation
  buildings, rounds 2-10 closed a candidate for none of the 24 that round 1 did not).
  The model is given the footprint with its near-collinear corners dropped (``simplify``, see
  :meth:`Generator._model_input`), and its solid stands on that footprint.
- ``procedural``: hip / gable / flat roofs from the straight skeleton (:mod:`cityweaver.generate.baselines`).
- ``lod1``: plain extrusion.

Features stream through in chunks (``chunk`` buildings at a time) so memory stays flat in the
number of buildings. The output keeps every input attribute and LoD unless ``replace_lods``.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.io.features import Feature
from cityweaver.errors import InputError
from cityweaver.generate.targets import BuildingInput, building_input, generation_targets
from cityweaver.geometry.shell import (
    SURFACE_GROUND,
    Shell,
    compact,
    fix_t_junctions,
    is_closed,
    shell_from_triangles,
    snap_to_footprint,
    solid_geometry,
)
from cityweaver.generate.baselines import (
    FootprintError,
    RoofParams,
    clean_footprint,
    lod1_shell,
    procedural_shell,
)

METHODS = ("model", "procedural", "lod1")
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "default"
BMQI_BINS = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0000001)


@dataclass
class GenerateOptions:
    """Everything the generate command can choose (the CLI maps its options onto this)."""

    method: str = "model"
    max_rounds: int = 10
    patience: int = 1                 # rounds in a row without a closed candidate; 0 = off
    simplify: float = 1.0             # footprint corners within this many bins of a line: dropped
    candidates: int = 4
    bmqi_threshold: float = 0.95
    top_p: float = 0.95
    temperature: float = 1.0
    roof: RoofParams = field(default_factory=RoofParams)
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

    def __init__(self, model_path: Path, images: Path | None = None, device: str = "cpu",
                 seed: int | None = 0, threads: int | None = 1):
        model_path = Path(model_path)
        if not model_path.exists():
            raise ModelUnavailable(f"no model at {model_path} (train one with `cityweaver "
                                   "train`, or use --method procedural)")
        try:
            from cityweaver.model.checkpoint import load_model
            from cityweaver.model.sample import sample
            from cityweaver.data.tokenizer import MeshTokenizer
        except ImportError as e:
            raise ModelUnavailable(f"the model code is not available ({e}); "
                                   "use --method procedural") from e
        if threads and device == "cpu":
            # oversubscribed intra-op threads made sampling ~20x slower on a shared 2-core box
            import torch

            torch.set_num_threads(int(threads))
        try:
            loaded = load_model(model_path, device=device)
        except InputError as e:
            raise ModelUnavailable(f"not a cityweaver model: {e}") from e
        except Exception as e:
            raise ModelUnavailable(f"not a cityweaver model ({type(e).__name__}: {e})",
                                   str(model_path)) from e
        # load_model gives the model (config.json as ``model.meta``); older builds gave a pair
        self.model, self.meta = loaded if isinstance(loaded, tuple) else \
            (loaded, getattr(loaded, "meta", {}) or {})
        self.sample_fn = sample
        cfg = self.model.cfg
        tok = self.meta.get("tokenizer") or {}
        self.tokenizer = MeshTokenizer(bins=int(tok.get("bins", cfg.bins)),
                                       mode=str(tok.get("mode", cfg.tokenizer_mode)))
        self.identity = {**model_identity(model_path),
                         "parameters": int(self.meta.get("parameters", 0))}
        self.image_size = int(self.meta.get("image_size", 64))
        self.images = None
        if images:
            try:
                self.images = _open_images(images)
            except InputError as e:  # one unreadable tile must not stop the city
                print(f"cityweaver: warning: {e}; generating without images", file=sys.stderr)
        self.seed = seed
        self.model_path, self.images_path = model_path, images  # for --jobs workers
        self.rounds_run = 0
        self.tokens_generated = 0
        self.sampling_seconds = 0.0
        self.without_image = 0

    def crops(self, epsg: int | None, inputs: list[BuildingInput], warn: Any) -> list[Any]:
        """One image crop per building, None where there is none (the model's "no image")."""
        if self.images is None:
            self.without_image += len(inputs)
            return [None] * len(inputs)
        from cityweaver.imagery.crop import building_crop
        from cityweaver.imagery.tiles import parse_crs

        crs = parse_crs(epsg) if epsg is not None else None
        out = []
        for b in inputs:
            try:
                img, has = building_crop(self.images, b.footprint, crs, self.image_size)
            except Exception as e:  # noqa: BLE001 - a bad tile must not stop the city
                warn(f"{b.object_id}: image: {e}; generated without image")
                img, has = None, False
            if not has and img is not None:
                warn(f"{b.object_id}: no tile covers it; generated without image")
            self.without_image += int(not has)
            out.append(img if has else None)
        return out

    def round(self, inputs: list[BuildingInput], images: list[Any], options: GenerateOptions,
              ) -> list[list[np.ndarray]]:
        """One sampling round: per building, ``candidates`` decoded triangle arrays (k, 3, 3)."""
        from cityweaver.data.tokenizer import PART_GENERATED

        prompts, boxes = [], []
        for b in inputs:
            ids, box = self.tokenizer.encode_prompt(clean_footprint(b.footprint), b.ground_z,
                                                    b.height)
            prompts.append(ids)
            boxes.append(box)
        seed = None if self.seed is None else self.seed + self.rounds_run
        self.rounds_run += 1
        t0 = time.perf_counter()
        seqs = self.sample_fn(self.model, prompts, images, n_candidates=options.candidates,
                              top_p=options.top_p, temperature=options.temperature, seed=seed,
                              max_faces=options.max_faces, precision=options.precision,
                              area_balance=SAMPLE_AREA_SLACK)
        self.sampling_seconds += time.perf_counter() - t0
        out = []
        for k, box in enumerate(boxes):
            cands = []
            for j, ids in enumerate(_candidates_of(seqs, k, options.candidates)):
                self.tokens_generated += max(0, len(ids) - len(prompts[k]))
                dec = self.tokenizer.decode(ids, box)
                cands.append(dec.triangles[dec.part == PART_GENERATED])
            out.append(cands)
        return out


def _open_images(path: Path) -> Any:
    """The tile index over ``path``; a missing or empty folder is a clear input error."""
    try:
        from cityweaver.imagery.tiles import TileIndex
    except ImportError as e:
        raise InputError(f"imagery support is not available ({e})", str(path)) from e
    with warnings.catch_warnings():  # reported below, one line per broken image
        warnings.simplefilter("ignore")
        index = TileIndex(Path(path))
    for msg in index.unreadable:
        print(f"cityweaver: warning: {msg}; that image is ignored", file=sys.stderr)
    if not len(index):
        raise InputError("no placed image tiles (world file, GeoTIFF or mesh-code name)",
                         str(path))
    return index


def _candidates_of(seqs: Any, k: int, n: int) -> list[Any]:
    """Candidates of prompt k from the sampler's building-major flat list."""
    return list(seqs[k * n:(k + 1) * n])


def shell_from_candidate(tris: np.ndarray, b: BuildingInput, step: np.ndarray) -> Shell | None:
    """Generated triangles (k, 3, 3) → a shell on the exact footprint, None when they cannot
    close it (:func:`encloses_floor`; checked before the costly merging).

    The floor is the input footprint itself (not the quantised prompt); generated vertices
    within one quantisation step of a footprint corner or of the ground are moved onto it,
    generated downward faces at ground level are dropped (the floor is already there), the
    rest is typed by the geometry module's semantics-free rule (walls = faces touching the
    ground ring, not "vertical faces"), coplanar same-type triangles are merged and
    T-junctions closed.
    """
    from cityweaver.geometry.mesh import classify_polygons

    poly = clean_footprint(b.footprint)
    ring = np.asarray(poly.exterior.coords)[:-1, :2]
    v = snap_to_footprint(tris.reshape(-1, 3), ring, b.ground_z, xy_tol=float(step[:2].max()),
                          z_tol=float(step[2]))
    floor = extrude_floor(poly, b.ground_z)
    nf = len(floor.vertices)
    verts = np.vstack([floor.vertices, v])
    gen_faces = np.arange(len(v)).reshape(-1, 3) + nf
    ftris = _fan(floor)
    faces = np.vstack([ftris, gen_faces])
    ftype = classify_polygons(verts, faces, np.arange(len(faces)), len(faces))
    keep = ftype[len(ftris):] != SURFACE_GROUND
    if not encloses_floor(verts, gen_faces[keep], poly.area):
        return None
    merged = shell_from_triangles(verts, gen_faces[keep], ftype[len(ftris):][keep])
    # the exact floor polygon, welded onto the merged shell's vertices
    shell = Shell(np.vstack([merged.vertices, floor.vertices]), merged.polygons, merged.types)
    base = len(merged.vertices)
    shell.add([[i + base for i in r] for r in floor.polygons[0]], SURFACE_GROUND)
    return fix_t_junctions(compact(shell))


FLUX_TOL = 1e-6  # relative; closed dataset decodes stay below 5e-11
# the sampler's early end (model.sample, area_balance): token-space areas are quantised, so
# the slack is wider than FLUX_TOL; 99.4 % of training buildings stay within it at every prefix
SAMPLE_AREA_SLACK = 0.01


def encloses_floor(vertices: np.ndarray, faces: np.ndarray, floor_area: float) -> bool:
    """Whether outward triangles can close a solid over a floor of ``floor_area`` m².

    Over a closed surface the signed areas projected on the xy plane cancel (the divergence
    theorem for the field (0, 0, 1)); the floor faces down, so the other faces must add up to
    +floor_area whatever their connectivity or T-junctions. A cheap necessary condition: it
    rejects nearly every candidate of an undertrained model before merging and validation.
    """
    t = vertices[faces]
    d1, d2 = t[:, 1, :2] - t[:, 0, :2], t[:, 2, :2] - t[:, 0, :2]
    area = 0.5 * float((d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum())
    return abs(area - floor_area) <= FLUX_TOL * max(floor_area, 1.0)


def extrude_floor(poly: Any, ground_z: float) -> Shell:
    """The footprint as one downward-facing ground polygon (with its holes)."""
    from cityweaver.generate.baselines import extrude

    box = extrude(poly, ground_z, ground_z + 1.0)
    ground = box.types.index(SURFACE_GROUND)
    used = sorted({i for r in box.polygons[ground] for i in r})
    remap = {o: k for k, o in enumerate(used)}
    return Shell(box.vertices[used], [[[remap[i] for i in r] for r in box.polygons[ground]]],
                 [SURFACE_GROUND])


def _fan(floor: Shell) -> np.ndarray:
    """Triangles of the floor polygon (earcut with holes), for classification only."""
    import mapbox_earcut as earcut

    rings = floor.polygons[0]
    ids = np.concatenate([np.asarray(r) for r in rings])
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = earcut.triangulate_float64(floor.vertices[ids, :2], ends).reshape(-1, 3)
    return ids[tri][:, ::-1]  # facing down like the floor polygon


# --- the loop ------------------------------------------------------------------------------

def warn_stderr(msg: str) -> None:
    """A per-building warning on stderr (the default of every generator and worker)."""
    print(f"cityweaver: warning: {msg}", file=sys.stderr, flush=True)


class Generator:
    """Turns BuildingInputs into Outcomes with the chosen method."""

    def __init__(self, options: GenerateOptions, runner: ModelRunner | None = None,
                 scorer: Scorer | None = None):
        self.options = options
        self.runner = runner
        self.scorer = scorer or Scorer()
        self.warn: Any = warn_stderr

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
            self.warn(f"{b.object_id}: scoring failed: {e}")
            return None, [] if is_closed(shell) else [302]

    def run(self, inputs: list[BuildingInput], epsg: int | None) -> list[Outcome]:
        """Outcomes for a chunk of usable buildings."""
        if self.options.method != "model" or self.runner is None:
            return [self.baseline(b, self.options.method) for b in inputs]
        return self._model_loop(inputs, epsg)

    def _model_loop(self, inputs: list[BuildingInput], epsg: int | None) -> list[Outcome]:
        opts = self.options
        images = self.runner.crops(epsg, inputs, self.warn)
        seen = [self._model_input(b) for b in inputs]
        best: list[Outcome | None] = [None] * len(inputs)
        done = np.zeros(len(inputs), dtype=bool)
        ran = np.zeros(len(inputs), dtype=int)  # rounds each building took part in
        dry = np.zeros(len(inputs), dtype=int)  # rounds in a row without a closed candidate
        for rnd in range(1, opts.max_rounds + 1):
            todo = np.flatnonzero(~done)
            if not len(todo):
                break
            try:
                cands = self.runner.round([seen[i] for i in todo], [images[i] for i in todo], opts)
            except Exception as e:  # noqa: BLE001 - the fallback below still builds every building
                self.warn(f"sampling failed in round {rnd} ({type(e).__name__}: {e}); "
                          "the procedural baseline is used")
                break
            ran[todo] = rnd
            for i, cs in zip(todo, cands):
                passed, closed = self._take_best(seen[i], cs, rnd, best, i, inputs[i])
                dry[i] = 0 if closed else dry[i] + 1
                done[i] = passed or (opts.patience > 0 and dry[i] >= opts.patience)
        return [self._finish(b, o, int(r)) for b, o, r in zip(inputs, best, ran)]

    def _model_input(self, b: BuildingInput) -> BuildingInput:
        """The building as the model is given it: footprint corners within ``simplify``
        quantisation steps (of the finer axis) of the line through their neighbours dropped.

        The tokens cannot tell such a corner from that line, and the model closes
        four-cornered footprints far more often than any other (on 40 validation buildings,
        all 16 quadrilaterals and none of the 24 others). Measured with 1 step: 17 → 24 of
        those 40 made by the model, 22 → 32 of the 84 buildings of the Dutch validation files
        (the stage-1 model); 18 of the 42 held-out PLATEAU ones either way. The solid's floor
        is then this footprint, within that distance of the input's; it is still scored
        against the input's.
        """
        if self.options.simplify <= 0 or b.footprint is None:
            return b
        from cityweaver.data.tokenizer import NormBox

        x0, y0, x1, y1 = b.footprint.bounds
        box = NormBox.from_footprint(np.array([[x0, y0], [x1, y1]]), 0.0, 1.0)
        step = 2.0 * float(self.runner.tokenizer.half_bin(box)[:2].min())  # the prompt's bins
        try:
            fp = clean_footprint(b.footprint, tol=max(0.01, self.options.simplify * step))
        except FootprintError:
            return b
        return replace(b, footprint=fp)

    def _take_best(self, b: BuildingInput, cands: list, rnd: int, best: list,
                   i: int, scored: BuildingInput | None = None) -> tuple[bool, bool]:
        """Score a round's candidates for one building ``b`` (as the model saw it; scored
        against ``scored``, default ``b``): (one passes, one closed a solid)."""
        step = self._quantum(b)
        closed = False
        for cand in cands:
            try:
                shell = shell_from_candidate(cand, b, step)
            except Exception:  # noqa: BLE001, S112 - a broken candidate is just a failed one
                continue
            if shell is None or len(shell.polygons) < 4 or not is_closed(shell):
                continue  # cannot pass validation (302/303): spare the BMQI and validator
            closed = True
            result, errors = self._safe_score(shell, scored or b)
            value = getattr(result, "bmqi", 0.0) if result is not None else 0.0
            current = best[i]
            cur_value = getattr(current.bmqi, "bmqi", -1.0) if current and current.bmqi else -1.0
            if current is None or (not errors, value) > (not current.errors, cur_value):
                best[i] = Outcome(shell, "model", rnd, result, errors)
            if not errors and value >= self.options.bmqi_threshold:
                best[i].rounds = rnd
                return True, True
        if best[i] is not None:
            best[i].rounds = rnd
        return False, closed

    def _quantum(self, b: BuildingInput) -> np.ndarray:
        """Size of one coordinate bin per axis at this building (the snapping tolerance)."""
        x0, y0, x1, y1 = b.footprint.bounds
        span = np.array([x1 - x0, y1 - y0, b.height or 0.0])
        return 1.1 * span / (0.95 * self.runner.tokenizer.bins)

    def _finish(self, b: BuildingInput, o: Outcome | None, ran: int) -> Outcome:
        """Keep the model's best valid solid; if no round gave one, the procedural fallback."""
        if o is not None and o.shell is not None and not o.errors:
            return o
        fb = self.baseline(b, "procedural")
        fb.fallback, fb.rounds = True, ran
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
    """Remove input geometries whose lod starts with one of ``prefixes`` (strip LoD2 inputs).

    Called before the generated solids are attached, so ``("2",)`` never drops those."""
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

    def text(self, scored: str | None = None) -> str:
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
        self.warn = warn or warn_stderr
        self.generator.warn = lambda msg: self.warn(msg)
        self.quiet = False             # no warnings (workers of a --jobs run too)

    @property
    def epsg(self) -> int | None:
        return getattr(self.source, "epsg", None)

    def summary_text(self) -> str:
        """The stderr summary, with the model's sampling figures when it ran."""
        text = self.summary.text(scored=self.generator.scorer.error)
        r = self.runner
        if r is None:
            return text
        tps = r.tokens_generated / max(r.sampling_seconds, 1e-9)
        lines = [(f"  model {r.identity['name']} ({r.identity['sha256']}): "
                  f"{r.tokens_generated} tokens in {r.sampling_seconds:.1f} s sampling, "
                  f"{tps:.0f} tokens/s")]
        if r.images is None:
            lines.append("  no --images: the model's no-image input was used for every building")
        elif r.without_image:
            lines.append(f"  {r.without_image} building(s) had no image (no-image input used)")
        return text + "\n" + "\n".join(lines)

    @property
    def stats(self) -> dict[str, Any]:
        return {"buildings": self.summary.buildings, "failed": self.summary.failed}

    def __iter__(self) -> Iterator[Feature]:
        if self.options.jobs > 1:
            from cityweaver.generate.workers import map_chunks

            results = map_chunks(self._chunks(), lambda: self.epsg, self.options,
                                 self.runner, quiet=self.quiet)
        else:
            results = (process_chunk(self.generator, chunk, i, self.epsg, self.warn)
                       for i, chunk in self._chunks())
        for res in results:
            self._absorb(res)
            yield from res.features
        self.summary.elapsed = time.perf_counter() - self.summary.started

    def _chunks(self) -> Iterator[tuple[int, list[Feature]]]:
        """(index, features) in input order; the CRS is checked on the first feature."""
        chunk: list[Feature] = []
        index = 0
        for feature in self.source:
            if not chunk and index == 0:
                self._check_crs()
            chunk.append(feature)
            if len(chunk) >= self.options.chunk:
                yield index, chunk
                index, chunk = index + 1, []
        if chunk:
            yield index, chunk

    def _absorb(self, res: ChunkResult) -> None:
        """Add one processed chunk's counts to the summary and the runner's figures."""
        self.summary.features += res.features_seen
        self.summary.failed += res.failed
        for o in res.outcomes:
            self.summary.add(o)
        if self.runner is not None and self.options.jobs > 1:  # serial runs count in place
            self.runner.tokens_generated += res.tokens
            self.runner.sampling_seconds += res.sampling_seconds
            self.runner.without_image += res.without_image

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
            "patience": self.options.patience, "simplify": self.options.simplify,
            "candidates": self.options.candidates, "bmqi_threshold": self.options.bmqi_threshold,
            "top_p": self.options.top_p, "temperature": self.options.temperature,
            "roof": asdict(self.options.roof)}}
        if self.runner is not None:
            meta["cw_model"] = self.runner.identity
        bmqi_mod = self.generator.scorer.bmqi
        if bmqi_mod is not None and hasattr(bmqi_mod, "CONSTANTS"):
            meta["cw_bmqi_definition"] = _jsonable(bmqi_mod.CONSTANTS)
        return meta


@dataclass
class ChunkResult:
    """One processed chunk: its features (solids attached) and what the summary needs.

    Outcomes keep their scores but not their shells (already attached), so a chunk done in
    a worker process travels back small."""

    features: list[Feature]
    outcomes: list[Outcome]
    features_seen: int
    failed: int
    tokens: int = 0
    sampling_seconds: float = 0.0
    without_image: int = 0


def process_chunk(generator: Generator, chunk: list[Feature], index: int, epsg: int | None,
                  warn: Any) -> ChunkResult:
    """Generate every usable building of one chunk of features, in place.

    The model's seeds follow the chunk's ``index`` (``index * max_rounds`` rounds before it),
    so a run gives the same buildings whether its chunks run in one process or in several.
    """
    runner = generator.runner
    before = (runner.tokens_generated, runner.sampling_seconds, runner.without_image) \
        if runner is not None else (0, 0.0, 0)
    if runner is not None:
        runner.rounds_run = index * generator.options.max_rounds
    jobs: list[tuple[Feature, BuildingInput]] = []
    failed = 0
    for feature in chunk:
        for oid in generation_targets(feature):
            b = building_input(feature, oid)
            for w in b.warnings:
                warn(f"{oid}: {w}")
            if b.problem:
                failed += 1
                warn(f"{oid}: {b.problem}; passed through unchanged")
                continue
            jobs.append((feature, b))
    for feature in chunk:  # inputs are read: now the stripped LoDs may go
        drop_lods(feature, generator.options.drop_lods)
    outcomes = generator.run([b for _, b in jobs], epsg)
    kept: list[Outcome] = []
    for (feature, b), o in zip(jobs, outcomes):
        if o.shell is None:
            failed += 1
            warn(f"{b.object_id}: {o.message}; passed through unchanged")
            continue
        attach(feature, b.object_id, o, generator.options)
        o.shell = None
        kept.append(o)
    after = (runner.tokens_generated, runner.sampling_seconds, runner.without_image) \
        if runner is not None else (0, 0.0, 0)
    return ChunkResult(chunk, kept, len(chunk), failed, after[0] - before[0],
                       after[1] - before[1], after[2] - before[2])


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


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
                             Path(images) if images else None, _device(options.device),
                             options.seed, options.threads)
    return GenerateStream(stream, options, runner)
