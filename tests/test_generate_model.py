"""The model path of `cityweaver generate`: decoded tokens → snapped, merged, closed solids; the
recurrent loop with a real (untrained) checkpoint, its fallback, images and bad models."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from cityweaver.cli import main
from cityweaver.data import tokenizer
from cityweaver.generate.baselines import procedural_shell
from cityweaver.generate.candidates import shell_from_candidate, snap_step
from cityweaver.generate.options import RoofParams
from cityweaver.geometry.footprint import clean_footprint
from cityweaver.geometry.shell import is_closed
from cityweaver.geometry.surfaces import SURFACE_GROUND, SURFACE_ROOF, SURFACE_WALL
from cityweaver.geometry.targets import BuildingInput
from cityweaver.io.cityjson.schema import validate_file
from tests.test_procedural import convex_footprints, orthogonal_non_convex_footprints


def _triangles(shell) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate a shell's (convex, hole-free) polygons, as a model would emit faces."""
    tris, types = [], []
    for rings, t in zip(shell.polygons, shell.types, strict=True):
        r = rings[0]
        tris += [shell.vertices[[r[0], r[k], r[k + 1]]] for k in range(1, len(r) - 1)]
        types += [t] * (len(r) - 2)
    return np.array(tris), np.array(types)


@pytest.mark.parametrize("fp,shape,exact", [
    (box(0, 0, 11.3, 7.1), "gable", True),
    (box(0, 0, 9.0, 9.0), "hip", True),
    # skeleton nodes inside a pentagon are quantised off their planes: triangles stay
    (Polygon([(0, 0), (10, 0), (12, 5), (5, 9), (-1, 4)]), "hip", False),
])
def test_tokenised_building_comes_back_closed_on_the_exact_footprint(fp, shape, exact):
    """Round trip through the real tokenizer (quantised to 128 bins) and the decode path."""
    x0, y0 = 38123.4, -11876.9
    from shapely.affinity import translate
    fp = translate(fp, x0, y0)
    shell, got = procedural_shell(fp, 3.2, 8.0, RoofParams(shape=shape))
    assert got == shape
    tris, types = _triangles(shell)
    tok = tokenizer.MeshTokenizer(bins=128)
    enc = tok.encode_triangles(tris, types)
    _, box_ = tok.encode_prompt(fp, 3.2, 8.0)
    dec = tok.decode(enc.ids, box_)
    gen = dec.triangles[dec.part == tokenizer.PART_GENERATED]
    b = BuildingInput("b", fp, 3.2, 8.0)
    step = snap_step(tok, b)  # a bin and a tenth of the prompt's box, per axis
    out = shell_from_candidate(gen, b, step)
    assert is_closed(out)
    # the floor is the exact footprint, at the exact ground height
    floor = [r for r, t in zip(out.polygons, out.types, strict=True) if t == SURFACE_GROUND]
    assert len(floor) == 1
    fv = out.vertices[floor[0][0]]
    assert np.allclose(fv[:, 2], 3.2)
    assert Polygon(fv[:, :2]).symmetric_difference(fp).area < 1e-6
    # coplanar triangles merged back: one polygon per roof plane and per wall
    assert out.types.count(SURFACE_WALL) == shell.types.count(SURFACE_WALL)
    if exact:
        assert out.types.count(SURFACE_ROOF) == shell.types.count(SURFACE_ROOF)
    else:
        assert shell.types.count(SURFACE_ROOF) <= out.types.count(SURFACE_ROOF) \
            <= int((types == SURFACE_ROOF).sum())
    assert abs(out.vertices[:, 2].max() - 11.2) <= step[2]


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    """A real checkpoint of the tiny config, untrained (it cannot draw buildings yet)."""
    import torch

    from cityweaver.model.checkpoint import config_by_name, save_model
    from cityweaver.model.transformer import MeshGenerator

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "untrained"
    save_model(MeshGenerator(config_by_name("tiny")), path)
    return path


def _one_building(tmp_path) -> str:
    doc = {"type": "CityJSON", "version": "2.0",
           "transform": {"scale": [0.001] * 3, "translate": [500.0, 700.0, 0.0]},
           "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/6677"},
           "CityObjects": {"b1": {"type": "Building", "attributes": {"measuredHeight": 7.0},
                                  "geometry": [{"type": "MultiSurface", "lod": "0",
                                                "boundaries": [[[0, 1, 2, 3]]]}]}},
           "vertices": [[0, 0, 4000], [10000, 0, 4000], [10000, 6000, 4000], [0, 6000, 4000]]}
    p = tmp_path / "one.city.json"
    p.write_text(json.dumps(doc))
    return str(p)


def test_untrained_model_runs_the_loop_and_falls_back_recorded(tmp_path, random_model):
    """A real checkpoint that cannot draw buildings yet: every round fails, procedural is used
    and recorded, the output is still schema-valid, the model's hash is in the metadata."""
    model = random_model
    out = tmp_path / "out.city.json"
    res = CliRunner().invoke(main, ["generate", _one_building(tmp_path), "--model", str(model),
                                    "--max-rounds", "1", "--candidates", "2", "--max-faces", "4",
                                    "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert validate_file(out) == []
    doc = json.loads(out.read_text())
    attrs = doc["CityObjects"]["b1"]["attributes"]
    if attrs["cw_method"] == "procedural":
        assert attrs["cw_fallback"] is True and attrs["cw_rounds"] == 1
    else:
        assert attrs["cw_method"] == "mesh" and attrs["cw_errors"] == []
    sha = hashlib.sha256((model / "model.safetensors").read_bytes()).hexdigest()[:16]
    assert doc["metadata"]["cw_model"]["sha256"] == sha
    assert "tokens/s" in res.output and "no-image input" in res.output


@pytest.mark.parametrize(("patience", "rounds"), [(1, 1), (2, 2), (0, 3)])
def test_patience_gives_up_a_building_that_never_closes(tmp_path, random_model, patience,
                                                        rounds):
    """The untrained model closes nothing: with --patience N the building falls back after N
    rounds, with 0 after all --max-rounds, and cw_rounds says which."""
    out = tmp_path / "out.city.json"
    res = CliRunner().invoke(main, ["generate", _one_building(tmp_path), "--model",
                                    str(random_model), "--max-rounds", "3", "--candidates", "2",
                                    "--max-faces", "4", "--patience", str(patience),
                                    "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    attrs = json.loads(out.read_text())["CityObjects"]["b1"]["attributes"]
    assert attrs["cw_method"] == "procedural" and attrs["cw_fallback"] is True
    assert attrs["cw_rounds"] == rounds


@settings(max_examples=30, deadline=None)
@given(w=st.floats(6, 40), h=st.floats(6, 40), t=st.floats(0.05, 0.95),
       off=st.floats(-0.4, 0.4))
def test_simplify_drops_corners_the_tokens_cannot_see(w, h, t, off):
    """A rectangle with an extra corner ``off`` quantisation steps from one side: at
    ``simplify`` 1 the model is given the rectangle (4 corners, within one step of the
    input), at 0 the five corners; a corner 3 steps out is kept either way."""
    from cityweaver.generate import DEFAULT_MESH_MODEL, GenerateOptions
    from cityweaver.generate.loop import MeshMethod
    from cityweaver.generate.runner import ModelRunner

    runner = ModelRunner(DEFAULT_MESH_MODEL)
    step = min(w, h) * 2.0 / (1.9 * (runner.tokenizer.bins - 1))

    def given_to_model(bump: float, simplify: float):
        fp = Polygon([(0, 0), (t * w, bump * step), (w, 0), (w, h), (0, h)])
        gen = MeshMethod(GenerateOptions(method="mesh", simplify=simplify), runner)
        b = BuildingInput("b", fp, 3.0, 8.0)
        return fp, gen._model_input(b).footprint

    fp, seen = given_to_model(off, 1.0)
    assert len(seen.exterior.coords) - 1 == 4
    assert seen.hausdorff_distance(fp) <= step + 1e-9
    if abs(off) * step > 0.02:  # clean_footprint's own 1 cm always applies
        assert len(given_to_model(off, 0.0)[1].exterior.coords) - 1 == 5
    assert len(given_to_model(3.0, 1.0)[1].exterior.coords) - 1 == 5


def _tile(folder, name: str, x0: float, y0: float, data: bytes | None = None) -> None:
    """A 64x64 PNG with a world file, 0.3125 m pixels, upper-left corner at (x0, y0)."""
    from PIL import Image

    folder.mkdir(exist_ok=True)
    if data is None:
        Image.fromarray(np.full((64, 64, 3), 120, np.uint8)).save(folder / f"{name}.png")
    else:
        (folder / f"{name}.png").write_bytes(data)
    (folder / f"{name}.pgw").write_text(f"0.3125\n0\n0\n-0.3125\n{x0 + 0.15625}\n{y0 - 0.15625}\n")


def test_images_missing_or_broken_are_warnings_not_failures(tmp_path, random_model):
    src = _one_building(tmp_path)
    args = ["--model", str(random_model), "--max-rounds", "1", "--candidates", "1",
            "--max-faces", "4"]
    tiles = tmp_path / "tiles"
    _tile(tiles, "far", 90000.0, 90020.0)  # covers nothing of ours: a missing tile
    res = CliRunner().invoke(main, ["generate", src, "--images", str(tiles), *args,
                                    "-o", str(tmp_path / "a.city.json")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "b1: no tile covers it" in res.output and "1 building(s) had no image" in res.output
    assert validate_file(tmp_path / "a.city.json") == []
    _tile(tiles, "broken", 495.0, 715.0, data=b"this is not a PNG at all")
    res = CliRunner().invoke(main, ["generate", src, "--images", str(tiles), *args,
                                    "-o", str(tmp_path / "b.city.json")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "broken.png: cannot read image" in res.output and "that image is ignored" in res.output
    assert validate_file(tmp_path / "b.city.json") == []
    # the broken file does not hide a good tile beside it: the building gets its image
    _tile(tiles, "good", 495.0, 715.0)
    res = CliRunner().invoke(main, ["generate", src, "--images", str(tiles), *args,
                                    "-o", str(tmp_path / "c.city.json")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "broken.png: cannot read image" in res.output
    assert "no tile covers it" not in res.output and "had no image" not in res.output
    assert validate_file(tmp_path / "c.city.json") == []


def test_loop_keeps_the_first_passing_candidate_and_skips_open_ones():
    """`_take_best` on real tokenizer output: an open candidate (a roof alone) is skipped without
    scoring, a tokenised gable house passes and ends the building's rounds as the model's."""
    from cityweaver.generate import DEFAULT_MESH_MODEL, GenerateOptions
    from cityweaver.generate.loop import MeshMethod
    from cityweaver.generate.runner import ModelRunner

    fp = box(38120.0, -11880.0, 38131.3, -11872.9)
    shell, _ = procedural_shell(fp, 3.2, 8.0, RoofParams(shape="gable"))
    tris, types = _triangles(shell)
    tok = tokenizer.MeshTokenizer(bins=128)
    _, box_ = tok.encode_prompt(fp, 3.2, 8.0)
    dec = tok.decode(tok.encode_triangles(tris, types).ids, box_)
    house = dec.triangles[dec.part == tokenizer.PART_GENERATED]
    roof_only = tris[types == SURFACE_ROOF]
    b = BuildingInput("b", fp, 3.2, 8.0)
    gen = MeshMethod(GenerateOptions(method="mesh"), ModelRunner(DEFAULT_MESH_MODEL))  # 128 bins
    best = [None]
    assert gen._take_best(b, [roof_only], 1, best, 0) == (False, False)
    assert best[0] is None  # open: never scored, never kept
    assert gen._take_best(b, [roof_only, house], 2, best, 0) == (True, True)
    o = best[0]
    assert o.method == "mesh" and o.rounds == 2 and o.errors == [] and o.bmqi.bmqi >= 0.95
    assert gen._finish(b, o, 2) is o


@settings(max_examples=40, deadline=None)
@given(fp=st.one_of(convex_footprints(), orthogonal_non_convex_footprints()),
       height=st.floats(3, 25), shape=st.sampled_from(["hip", "gable", "flat"]),
       drop=st.integers(0, 1000))
def test_a_closed_solid_encloses_its_floor_and_a_missing_roof_face_does_not(fp, height, shape,
                                                                             drop):
    """The cheap pre-check of the loop is never wrong on a closed solid (procedural houses of
    every roof shape on convex and L/T/U footprints), and catches a roof with a hole."""
    from cityweaver.generate.candidates import encloses_floor
    from cityweaver.geometry import mesh_from_geometry
    from cityweaver.geometry.shell import solid_geometry

    shell, _ = procedural_shell(fp, 2.0, height, RoofParams(shape=shape))
    mesh = mesh_from_geometry(solid_geometry(shell), shell.vertices)  # earcut, outward
    verts, faces, types = mesh.vertices, mesh.faces, mesh.face_type
    body = types != SURFACE_GROUND
    area = clean_footprint(fp).area  # the floor the shell stands on
    assert encloses_floor(verts, faces[body], area)
    roof = np.flatnonzero(types == SURFACE_ROOF)
    gone = roof[drop % len(roof)]
    holed = np.delete(faces, gone, axis=0)[np.delete(body, gone)]
    assert not encloses_floor(verts, holed, area)


def test_round_seeds_follow_the_chunk_and_rounds_run_only_counts(random_model):
    """The seed of a round is seed + chunk * max_rounds + round - 1, whatever ran before in
    the process; ``rounds_run`` is a plain counter that seeding never overwrites."""
    from cityweaver.generate import GenerateOptions
    from cityweaver.generate.loop import MeshMethod
    from cityweaver.generate.runner import ModelRunner

    runner = ModelRunner(random_model)
    method = MeshMethod(GenerateOptions(max_rounds=2, patience=0, candidates=1, max_faces=4,
                                         seed=7), runner)
    seeds: list[int | None] = []
    sample_round = runner.round

    def spy(inputs, images, options, seed):
        seeds.append(seed)
        return sample_round(inputs, images, options, seed)

    runner.round = spy  # type: ignore[method-assign]
    b = BuildingInput("b", box(0, 0, 10, 6), 4.0, 7.0)
    method.run([b], None, 3)
    assert seeds == [13, 14] and runner.rounds_run == 2
    method.run([b], None, 0)
    assert seeds == [13, 14, 7, 8] and runner.rounds_run == 4
