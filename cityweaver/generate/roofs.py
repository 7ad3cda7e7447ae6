"""``--method model``: the roof model decides each building's roof; walls follow the footprint.

Per chunk of buildings: each footprint is cleaned (:func:`clean_footprint`, as the LoD1 and
procedural baselines clean it), its crop is cut from the tiles (none: the model's no-image
input), and one batched forward pass of :class:`~cityweaver.model.roofnet.RoofNet` gives each
building a predicted height map and its roof-kind, ridge-axis and level probabilities. Every
roof structure (:func:`~cityweaver.geometry.roof_fit.fit_roofs`, and two wings where the
footprint has a concave corner) is fitted to the predicted heights and ranked by

    RMSE to the predicted map (m) + weight × -log p(kind, axis, levels)

so the ranking is what the image says, not what a validity score can see. The weight, and
whether the kind head alone decides flat against pitched (the fits then rank within that
class), are the model's :class:`RoofChoice`, calibrated on its training areas; so is what a
roof-type attribute of the input says
(:mod:`~cityweaver.generate.attribute_prior`), folded into the kind probabilities first. The best
``candidates`` are built (:func:`~cityweaver.geometry.roof_solid.solid_from_cells`) and scored
with BMQI and the LoD2.0 validator, in rank order; the first with no validator error and BMQI
>= ``bmqi_threshold`` is kept, else the best-ranked valid one. When none is valid, the building
gets the flat roof the model's heights call for (the flat fit: an LoD1-like prism), marked
``cw_fallback``; never a pitched roof by default. A footprint no solid can stand on is a
failure with its reason (``cw_method: "failed"``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cityweaver import log
from cityweaver.data.roof_inputs import SIZE, RoofInput, channels, roof_input, window_of
from cityweaver.generate.attribute_prior import AttributePrior
from cityweaver.generate.methods import Method, ModelUnavailable
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.runner import open_images
from cityweaver.generate.scoring import Outcome, safe_score
from cityweaver.geometry.extrude import prism
from cityweaver.geometry.footprint import FootprintError, clean_footprint
from cityweaver.geometry.roof_fit import RoofFit, RoofFitter
from cityweaver.geometry.roof_primitives import KINDS, roof_cells
from cityweaver.geometry.roof_solid import PartitionError, solid_from_cells
from cityweaver.geometry.shell import Shell
from cityweaver.geometry.targets import BuildingInput
from cityweaver.imagery.crop import MIN_COVERAGE, crop
from cityweaver.imagery.tiles import TileSource, parse_crs
from cityweaver.model.roofnet import load_roofnet, model_identity

LIKELIHOOD_WEIGHT = 0.1  # metres of height-map RMSE per nat of the model's roof probabilities
MIN_EAVE = 0.5           # metres: generated eaves stay at least this high above the ground
OTHER_CLASS = 1000.0     # rank added to a fit of the class the kind head did not choose
WINGS_GAIN = 0.02        # metres of height-map RMSE a two-wing roof must gain over one shape


@dataclass(frozen=True)
class RoofChoice:
    """How the fitted roofs are ranked, as the model's ``config.json`` sets it (``"choice"``;
    models without one get the defaults).

    ``flat_above``: where set, the kind head alone decides flat against pitched — flat where
    p(flat) is above this — and the fits of the other class rank behind every fit of the
    chosen one: they are tried only where no solid of the chosen class is valid.
    Why: on the model's training areas the head's flat/pitched call agrees with the ground
    truth more often than the class of the best-ranked fit (``bench/roof_choice.py``), and
    the fits then do what they are good at, the shape within the class.

    ``attributes``: what the input's roof-type attributes say
    (:class:`~cityweaver.generate.attribute_prior.AttributePrior`), folded into the kind
    head's probabilities before the call and the ranking; None: the image alone decides.
    """

    likelihood_weight: float = LIKELIHOOD_WEIGHT
    flat_above: float | None = None
    attributes: AttributePrior | None = None

    @classmethod
    def of(cls, config: dict[str, Any]) -> RoofChoice:
        raw = config.get("choice") or {}
        if not isinstance(raw, dict):
            raise ValueError("config.json: \"choice\" is not an object")
        weight = float(raw.get("likelihood_weight", LIKELIHOOD_WEIGHT))
        flat_above = raw.get("flat_above")
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"config.json: choice.likelihood_weight {weight} is not >= 0")
        if flat_above is not None and not 0.0 <= float(flat_above) <= 1.0:
            raise ValueError(f"config.json: choice.flat_above {flat_above} is not in [0, 1]")
        try:
            prior = AttributePrior.of(raw.get("attributes"))
        except ValueError as e:
            raise ValueError(f"config.json: {e}") from e
        return cls(weight, None if flat_above is None else float(flat_above), prior)

    def class_penalty(self, kind: str, pred: dict[str, Any]) -> float:
        """OTHER_CLASS for a fit whose flat/pitched class the kind head did not choose."""
        if self.flat_above is None:
            return 0.0
        head_flat = float(pred["kind"][KINDS.index("flat")]) > self.flat_above
        return 0.0 if (kind == "flat") == head_flat else OTHER_CLASS


DEFAULT_CHOICE = RoofChoice()


class RoofMethod(Method):
    """The roof model, its fitted roofs scored by BMQI and the validator."""

    name = "model"

    def __init__(self, options: GenerateOptions) -> None:
        super().__init__(options)
        if options.threads:
            torch.set_num_threads(int(options.threads))
        path = Path(options.model_path)
        if not path.exists():
            raise ModelUnavailable(f"no model at {path} (train one with `cityweaver dataset` "
                                   "and `cityweaver train`, or use --method procedural)")
        try:
            self.net, self.config = load_roofnet(path)
            self.choice = RoofChoice.of(self.config)
        except Exception as e:
            raise ModelUnavailable(f"not a cityweaver roof model: {e}") from e
        self.identity = model_identity(path)
        self.images: TileSource | None = None
        if options.images:
            try:
                self.images = open_images(Path(options.images), options.zoom)
            except Exception as e:  # noqa: BLE001 - one unreadable folder must not stop the city
                log.warn(f"{e}; generating without images")
        self.without_image = 0
        self.with_attributes = 0
        self.wings = 0
        self.seconds = 0.0
        self.kinds: dict[str, int] = {}

    # --- what the stream asks ----------------------------------------------------------
    def counters(self) -> dict[str, float]:
        out: dict[str, float] = {"without_image": self.without_image,
                                 "with_attributes": self.with_attributes,
                                 "two_wings": self.wings, "model_seconds": self.seconds}
        out.update({f"roof:{k}": v for k, v in self.kinds.items()})
        return out

    def metadata(self) -> dict[str, Any]:
        choice: dict[str, Any] = {"likelihood_weight": self.choice.likelihood_weight}
        if self.choice.flat_above is not None:
            choice["flat_above"] = self.choice.flat_above
        if self.choice.attributes is not None:
            choice["attributes"] = (sorted(self.choice.attributes.tables)
                                    if self.options.use_attributes else "ignored")
        return {"cw_model": {**self.identity, "choice": choice}}

    def summary_lines(self, counters: dict[str, float]) -> list[str]:
        kinds = {k[5:]: int(v) for k, v in counters.items() if k.startswith("roof:")}
        lines = [f"  roof model {self.identity['name']} ({self.identity['sha256']}): "
                 f"{counters.get('model_seconds', 0.0):.1f} s in the network and the fits",
                 "  roofs written: " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
                 + (f" ({int(counters['two_wings'])} of them two wings)"
                    if counters.get("two_wings") else "")]
        if self.images is None:
            lines.append("  no --images: the model's no-image input was used for every building")
        elif counters.get("without_image"):
            lines.append(f"  {int(counters['without_image'])} building(s) had no image")
        if counters.get("with_attributes"):
            lines.append(f"  {int(counters['with_attributes'])} building(s) carried a roof "
                         "type the model weighed in (--ignore-attributes: the image alone)")
        return lines

    # --- the method ----------------------------------------------------------------------
    def run(self, inputs: list[BuildingInput], epsg: int | None, chunk: int) -> list[Outcome]:
        t0 = time.perf_counter()
        outs = [got if isinstance(got, Outcome) else self._building(b, *got)
                for b, got in zip(inputs, self.predictions(inputs, epsg), strict=True)]
        self.seconds += time.perf_counter() - t0
        return outs

    def predictions(self, inputs: list[BuildingInput], epsg: int | None
                    ) -> list[Outcome | tuple[Any, RoofInput, dict[str, Any]]]:
        """Per building, its cleaned footprint, model input and the model's prediction (one
        batched forward pass), or the failed Outcome of a footprint no solid can stand on.
        (Also what ``bench/roof_choice.py`` calibrates the :class:`RoofChoice` on.)"""
        out: list[Outcome | tuple[Any, RoofInput, dict[str, Any]]] = []
        ready: list[tuple[int, Any, RoofInput, np.ndarray | None]] = []
        crs = parse_crs(epsg) if epsg is not None else None
        for i, b in enumerate(inputs):
            try:
                fp = clean_footprint(b.usable()[0])
            except (FootprintError, ValueError) as e:
                out.append(Outcome(None, "failed", message=str(e)))
                continue
            image = self._crop(b, fp, crs)
            inp = roof_input(fp, float(b.height or 0), b.attributes, epsg, b.height_source,
                             image is not None, lod1_height=b.lod1_height)
            ready.append((i, fp, inp, image))
            out.append(Outcome(None, "failed", message="not generated"))  # set below
        preds = self._predict([(inp, img) for _, _, inp, img in ready])
        for (i, fp, inp, _), pred in zip(ready, preds, strict=True):
            out[i] = (fp, inp, self._with_attributes(pred, inputs[i]))
        return out

    def _with_attributes(self, pred: dict[str, Any], b: BuildingInput) -> dict[str, Any]:
        """The prediction with the kind probabilities the building's attributes move
        (``declared``: whether they declare the roof pitched)."""
        prior = self.choice.attributes
        if prior is None or not self.options.use_attributes:
            return pred
        kind, declared = prior.apply(pred["kind"], b.attributes)
        if not np.allclose(kind, pred["kind"]):
            self.with_attributes += 1
        return {**pred, "kind": kind, "declared": declared}

    def _crop(self, b: BuildingInput, fp: Any, crs: Any) -> np.ndarray | None:
        if self.images is None:
            self.without_image += 1
            return None
        try:
            img, coverage = crop(self.images, window_of(fp), crs, SIZE)
        except Exception as e:  # noqa: BLE001 - a bad tile must not stop the city
            log.warn(f"{b.object_id}: image: {e}; generated without image")
            img, coverage = None, 0.0
        if coverage < MIN_COVERAGE:
            self.without_image += 1
            return None
        return img

    def _predict(self, items: list[tuple[RoofInput, np.ndarray | None]]) -> list[dict[str, Any]]:
        if not items:
            return []
        x = torch.from_numpy(np.stack([channels(img, inp) for inp, img in items]))
        s = torch.from_numpy(np.stack([inp.scalars for inp, _ in items]))
        with torch.no_grad():
            out = self.net(x, s)
        height = out["height"].numpy()
        probs = {k: torch.softmax(out[k], dim=1).numpy() for k in ("kind", "axis", "levels")}
        top = out["top"].numpy() if "top" in out else None
        return [{"height": height[k], **{n: p[k] for n, p in probs.items()},
                 **({"top": float(top[k])} if top is not None else {})}
                for k in range(len(items))]

    def _building(self, b: BuildingInput, fp: Any, inp: RoofInput, pred: dict[str, Any]
                  ) -> Outcome:
        ground = b.usable()[1]
        fits = self.fits(b, fp, inp, pred, self.choice)
        ranked = sorted(fits, key=lambda f: rank(f, pred, self.choice))
        best: Outcome | None = None
        for k, fit in enumerate(ranked[:self.options.candidates], start=1):
            if best is not None and self.choice.class_penalty(fit.kind, pred):
                break  # a valid roof of the class the head chose beats any of the other
            shell = build_roof(fp, ground, fit)
            if shell is None:
                continue
            result, errors = safe_score(shell, fp, b.object_id)
            if errors:
                continue
            out = Outcome(shell, "model", k, result, errors, roof_type=fit.kind,
                          extra={"cw_roof_levels": 2 if fit.stepped else 1,
                                 "cw_roof_structure": structure(fit)})
            if result is None or result.bmqi >= self.options.bmqi_threshold:
                return self._kept(out)
            best = best or out
        if best is not None:
            return self._kept(best)
        return self._flat_fallback(b, fp, ground, fits, len(ranked[:self.options.candidates]))

    def fits(self, b: BuildingInput, fp: Any, inp: RoofInput, pred: dict[str, Any],
             choice: RoofChoice) -> list[RoofFit]:
        """The roof structures fitted to the predicted heights that can reach the candidates
        under ``choice`` (:func:`ranked_fits`), in metres."""
        _, ground, height = b.usable()
        z = pred["height"] * height + ground
        top = ground + height * (1.0 + pred["top"]) if "top" in pred else None
        rise = None
        if pred.get("declared") and choice.attributes is not None:
            rise = {k: share * height for k, share in choice.attributes.rise.items()}
        return ranked_fits(fp, inp.grid(), inp.mask, z, top, pred, self.options.candidates,
                           choice, rise)

    def _kept(self, out: Outcome) -> Outcome:
        kind = out.roof_type or "flat"
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if (out.extra or {}).get("cw_roof_structure") == "two wings":
            self.wings += 1
        return out

    def _flat_fallback(self, b: BuildingInput, fp: Any, ground: float, fits: list[RoofFit],
                       tried: int) -> Outcome:
        flat = next((f for f in fits if f.name == "flat"), None)
        _, _, height = b.usable()
        top = flat.main.r if flat is not None else ground + height
        shell = prism(fp, ground, max(top, ground + MIN_EAVE))
        result, errors = safe_score(shell, fp, b.object_id)
        return self._kept(Outcome(shell, "model", tried, result, errors, fallback=True,
                                  roof_type="flat", extra={"cw_roof_levels": 1,
                                                           "cw_roof_structure": "one shape"}))


def structure(fit: RoofFit) -> str:
    """What ``cw_roof_structure`` says of a fitted roof."""
    return "two wings" if fit.wings else "main on base" if fit.two_level else "one shape"


def rank(fit: RoofFit, pred: dict[str, Any], choice: RoofChoice = DEFAULT_CHOICE) -> float:
    """A fit's rank: RMSE to the predicted heights plus the weighted -log probability of its
    kind, ridge axis (ridged kinds only) and levels under the model (plus
    :meth:`RoofChoice.class_penalty`); a two-wing roof, which the model's heads do not name
    (it counts as its main wing's kind, two levels where both wings are flat:
    :attr:`RoofFit.stepped`), also pays WINGS_GAIN."""
    return (fit.rmse + bound(fit.kind, fit.stepped, fit.across, pred, choice)
            + (WINGS_GAIN if fit.wings else 0.0))


def bound(kind: str, two_level: bool, across: bool, pred: dict[str, Any],
          choice: RoofChoice) -> float:
    """The part of :func:`rank` that does not depend on the fit's RMSE: a lower bound of the
    rank of any fit of this structure."""
    return (choice.likelihood_weight * nll(kind, two_level, across, pred)
            + choice.class_penalty(kind, pred))


def nll(kind: str, two_level: bool, across: bool, pred: dict[str, Any]) -> float:
    """-log p(kind, levels, ridge axis) of a roof structure under the model's prediction."""
    out = -math.log(float(pred["kind"][KINDS.index(kind)]) + 1e-6)
    out -= math.log(float(pred["levels"][int(two_level)]) + 1e-6)
    if kind in ("gable", "hip", "halfhip"):
        out -= math.log(float(pred["axis"][int(across)]) + 1e-6)
    return out


def ranked_fits(fp: Any, xy: np.ndarray, mask: np.ndarray, z: np.ndarray, top: float | None,
                pred: dict[str, Any], candidates: int,
                choice: RoofChoice = DEFAULT_CHOICE,
                declared_rise: Mapping[str, float] | None = None) -> list[RoofFit]:
    """The fits of :func:`fit_roofs` that can reach the best ``candidates`` by :func:`rank`,
    in :func:`fit_roofs` order.

    A fit's rank is at least its :func:`bound` (its RMSE is not negative), so once the
    one-level fits are known, a two-level shape whose bound alone exceeds the
    ``candidates``-th best rank cannot be among the candidates and is not fitted: the same
    candidates in the same order as fitting everything, at a fraction of the cost where the
    model calls the roof one-level (most buildings).

    ``declared_rise`` (metres per pitched kind): the input's attributes declare the roof
    pitched; where no pitched structure fits the heights, the pitched structures at these
    rises (:meth:`RoofFitter.at_rise`) join the fits.
    """
    fitter = RoofFitter(fp, xy, mask, z, top=top)
    one = fitter.one_level()
    if declared_rise and not any(f.kind != "flat" for f in one):
        one += fitter.at_rise(declared_rise)
    ranks = sorted(rank(f, pred, choice) for f in one)
    cutoff = ranks[candidates - 1] if len(ranks) >= candidates else math.inf

    def keep(name: str, two_level: bool = True, extra: float = 0.0) -> bool:
        kind, _, rest = name.partition("-")
        return bound(kind, two_level, rest.startswith("short"), pred, choice) + extra <= cutoff

    two = fitter.two_levels(keep)
    wings = fitter.wings(lambda name: keep(name, name == "flat", WINGS_GAIN))
    return sorted(one + two + wings, key=RoofFit.score)


def build_roof(footprint: Any, ground: float, fit: RoofFit) -> Shell | None:
    """The closed solid of a fitted roof on the footprint, or None where it cannot be built."""
    prims = [replace(p, e=max(p.e, ground + MIN_EAVE), r=max(p.r, ground + MIN_EAVE + 0.1))
             for p in fit.prims]
    try:
        return solid_from_cells(footprint, ground, roof_cells(footprint, prims), noded=True)
    except PartitionError:
        return None


__all__ = ["DEFAULT_CHOICE", "RoofChoice", "RoofMethod", "bound", "build_roof", "nll", "rank",
           "ranked_fits"]
