"""``--method mesh``: the paper's triangle-token model in its recurrent BMQI-guided loop (§3.2.3).

Each round samples ``candidates`` sequences per building (many buildings in one batch),
decodes them to metres at the building's place, snaps the floor to the footprint, merges
coplanar triangles, and scores every candidate with BMQI and the LoD2.0 validator
(:mod:`cityweaver.generate.candidates`). A building is done at its first candidate with
BMQI >= threshold and no validator error, else the best candidate after ``max_rounds`` is
kept, and if no round produced a valid solid at all the procedural baseline is used and
recorded (``cw_method = "procedural"``, ``cw_fallback = true``). A building none of whose
candidates closed a solid in ``patience`` rounds in a row is given up to that fallback early:
the model has not learned it, and more draws rarely change that (on 40 validation buildings,
rounds 2-10 closed a candidate for none of the 24 that round 1 did not). The model is given
the footprint with its near-collinear corners dropped (``simplify``, see
:meth:`MeshMethod._model_input`), and its solid stands on that footprint.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver import log
from cityweaver.data.tokenizer import NormBox
from cityweaver.generate.baselines import ProceduralMethod
from cityweaver.generate.candidates import shell_from_candidate, snap_step
from cityweaver.generate.methods import Method
from cityweaver.generate.options import GenerateOptions
from cityweaver.generate.runner import ModelRunner
from cityweaver.generate.scoring import Outcome, safe_score
from cityweaver.geometry.footprint import FootprintError, clean_footprint
from cityweaver.geometry.mesh import mesh_from_geometry
from cityweaver.geometry.roof_types import is_pitched
from cityweaver.geometry.shell import is_closed, solid_geometry
from cityweaver.geometry.targets import BuildingInput


class MeshMethod(Method):
    """The shipped (or a given) model in the BMQI loop, the procedural roof as its fallback."""

    name = "mesh"

    def __init__(self, options: GenerateOptions, runner: ModelRunner | None = None) -> None:
        super().__init__(options)
        self.runner = runner or ModelRunner(options.model_path,
                                            Path(options.images) if options.images else None,
                                            options.device, options.threads, options.zoom)
        self.fallback = ProceduralMethod(options)

    # --- what the stream asks -----------------------------------------------------------
    def counters(self) -> dict[str, float]:
        r = self.runner
        return {"tokens": r.tokens_generated, "sampling_seconds": r.sampling_seconds,
                "without_image": r.without_image}

    def metadata(self) -> dict[str, Any]:
        return {"cw_model": self.runner.identity}

    def summary_lines(self, counters: dict[str, float]) -> list[str]:
        ident = self.runner.identity
        tokens, seconds = int(counters.get("tokens", 0)), counters.get("sampling_seconds", 0.0)
        lines = [(f"  model {ident['name']} ({ident['sha256']}): {tokens} tokens in "
                  f"{seconds:.1f} s sampling, {tokens / max(seconds, 1e-9):.0f} tokens/s")]
        if self.runner.images is None:
            lines.append("  no --images: the model's no-image input was used for every building")
        elif counters.get("without_image"):
            lines.append(f"  {int(counters['without_image'])} building(s) had no image "
                         "(no-image input used)")
        return lines

    # --- the loop -------------------------------------------------------------------------
    def round_seed(self, chunk: int, rnd: int) -> int | None:
        """The sampling seed of round ``rnd`` (from 1) of chunk ``chunk``: a run gives the same
        buildings whether its chunks run in one process or in several."""
        seed = self.options.seed
        return None if seed is None else seed + chunk * self.options.max_rounds + rnd - 1

    def run(self, inputs: list[BuildingInput], epsg: int | None, chunk: int) -> list[Outcome]:
        opts = self.options
        images = self.runner.crops(epsg, inputs)
        seen = [self._model_input(b) for b in inputs]
        best: list[Outcome | None] = [None] * len(inputs)
        # a footprint no prompt can be made of goes straight to the fallback: one such
        # building must not stop the sampling of its whole chunk
        done = np.array([not _promptable(b) for b in seen], dtype=bool)
        ran = np.zeros(len(inputs), dtype=int)  # rounds each building took part in
        dry = np.zeros(len(inputs), dtype=int)  # rounds in a row without a closed candidate
        for rnd in range(1, opts.max_rounds + 1):
            todo = np.flatnonzero(~done)
            if not len(todo):
                break
            try:
                cands = self.runner.round([seen[i] for i in todo], [images[i] for i in todo],
                                          opts, self.round_seed(chunk, rnd))
            except Exception as e:  # noqa: BLE001 - the fallback below still builds every building
                log.warn(f"sampling failed in round {rnd} ({type(e).__name__}: {e}); "
                         "the procedural baseline is used")
                break
            ran[todo] = rnd
            for i, cs in zip(todo.tolist(), cands, strict=True):
                passed, closed = self._take_best(seen[i], cs, rnd, best, i, inputs[i])
                dry[i] = 0 if closed else dry[i] + 1
                done[i] = passed or (opts.patience > 0 and dry[i] >= opts.patience)
        return [self._finish(b, o, int(r)) for b, o, r in zip(inputs, best, ran, strict=True)]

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
        x0, y0, x1, y1 = b.footprint.bounds
        box = NormBox.from_footprint(np.array([[x0, y0], [x1, y1]]), 0.0, 1.0)
        step = float(self.runner.tokenizer.bin_size(box)[:2].min())  # the prompt's bins
        try:
            fp = clean_footprint(b.footprint, tol=max(0.01, self.options.simplify * step),
                                 inward=False)
        except FootprintError:
            return b
        return replace(b, footprint=fp)

    def _take_best(self, b: BuildingInput, cands: list[np.ndarray], rnd: int,
                   best: list[Outcome | None], i: int,
                   scored: BuildingInput | None = None) -> tuple[bool, bool]:
        """Score a round's candidates for one building ``b`` (as the model saw it; scored
        against ``scored``, default ``b``): (one passes, one closed a solid)."""
        step = snap_step(self.runner.tokenizer, b)
        target = scored or b
        closed = False
        for cand in cands:
            try:
                shell = shell_from_candidate(cand, b, step)
            except Exception:  # noqa: BLE001 - a broken candidate is just a failed one
                continue
            if shell is None or len(shell.polygons) < 4 or not is_closed(shell):
                continue  # cannot pass validation (302/303): spare the BMQI and validator
            closed = True
            result, errors = safe_score(shell, clean_footprint(target.footprint),
                                        target.object_id)
            value = result.bmqi if result is not None else 0.0
            current = best[i]
            cur_value = current.bmqi.bmqi if current is not None and current.bmqi else -1.0
            if current is None or (not errors, value) > (not current.errors, cur_value):
                best[i] = Outcome(shell, "mesh", rnd, result, errors)
            if not errors and value >= self.options.bmqi_threshold:
                kept = best[i]
                assert kept is not None
                kept.rounds = rnd
                return True, True
        kept = best[i]
        if kept is not None:
            kept.rounds = rnd
        return False, closed

    def _finish(self, b: BuildingInput, o: Outcome | None, ran: int) -> Outcome:
        """Keep the model's best valid solid; if no round gave one, the procedural fallback."""
        if o is not None and o.shell is not None and not o.errors:
            mesh = mesh_from_geometry(solid_geometry(o.shell), o.shell.vertices)
            o.roof_type = "pitched" if is_pitched(mesh) else "flat"
            return o
        fb = self.fallback.outcome(b)
        fb.fallback, fb.rounds = True, ran
        return fb


def _promptable(b: BuildingInput) -> bool:
    """Whether the building's footprint cleans into a polygon the tokenizer can prompt with."""
    try:
        clean_footprint(b.usable()[0])
    except (FootprintError, ValueError):
        return False
    return True


__all__ = ["MeshMethod"]
