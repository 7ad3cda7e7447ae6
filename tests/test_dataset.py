"""Datasets from data/samples/ (and a slice of the corpus): shards, manifest, decoding, crops,
split by area, augmentation, and the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cityweaver.data.augment import rotate_sample
from cityweaver.data.shards import (
    CITYWEAVER_DATASET_VERSION,
    collate,
    iter_samples,
    load_split,
    read_manifest,
    read_shard,
)
from cityweaver.data.tokenizer import PART_FLOOR, MeshTokenizer, NormBox
from cityweaver.imagery.crop import CropWindow, footprint_mask
from cityweaver.imagery.render import GREENNESS_THRESHOLD

ARRAYS = {"tokens": np.int32, "offsets": np.int64, "prompt_len": np.int32, "box": np.float64,
          "image": np.uint8, "has_image": np.bool_, "id": np.dtype("<U96"),
          "source": np.dtype("<U32"), "area": np.dtype("<U64"), "n_faces": np.int32}


def _meshes_by_id(paths):
    from cityweaver.geometry import mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    out = {}
    for p in paths:
        for f in open_buildings([p]):
            m = mesh_from_feature(f, min_lod=2)
            if m is not None:
                out[f.id] = m
    return out


def _roof_mask(img: np.ndarray) -> np.ndarray:
    f = img.astype(np.float32)
    return f[..., 1] - (f[..., 0] + f[..., 2]) / 2 < GREENNESS_THRESHOLD


def test_manifest_and_shards(sample_dataset) -> None:
    m = read_manifest(sample_dataset)
    assert m["cityweaver_dataset_version"] == CITYWEAVER_DATASET_VERSION
    assert m["tokenizer"]["bins"] == 128 and m["tokenizer"]["mode"] == "axis"
    n = {"train": 0, "val": 0}
    areas = {"train": set(), "val": set()}
    for split in ("train", "val"):
        for s in m["shards"][split]:
            arrays = read_shard(sample_dataset / s["file"])
            assert set(arrays) == set(ARRAYS)
            for k, dt in ARRAYS.items():
                assert arrays[k].dtype == dt, k
            k = len(arrays["prompt_len"])
            assert k == s["n"] and arrays["offsets"][-1] == len(arrays["tokens"])
            assert arrays["image"].shape == (k, 64, 64, 3) and arrays["box"].shape == (k, 6)
            n[split] += k
            areas[split] |= set(arrays["area"].tolist())
    c = m["counts"]
    assert (c["train"], c["val"]) == (n["train"], n["val"])
    assert sum(v["train"] + v["val"] for v in c["per_source"].values()) == sum(n.values())
    assert not areas["train"] & areas["val"]  # split by area, never by building
    assert n["val"] > 0 and n["train"] > n["val"]
    # every building read is a sample or a counted skip
    assert c["buildings_read"] == sum(n.values()) + sum(m["skipped"].values())
    assert sum(f["samples"] for f in m["sources"]) == sum(n.values())
    assert c["with_image"] == sum(n.values())  # every sample building lies on a tile
    assert set(m["skipped"]) == {"no_lod2", "too_many_faces", "invalid_geometry",
                                 "no_footprint", "duplicate"}


def test_decoded_samples_give_the_buildings_back(sample_dataset, samples) -> None:
    meshes = _meshes_by_id(sorted(samples.glob("*.gml")))
    tok = MeshTokenizer(128)
    checked = 0
    for tokens, _pl, _img, _has, box, sid, n_faces in iter_samples(sample_dataset, "train"):
        mesh = meshes[sid]
        nb = NormBox.from_array(box)
        dec = tok.decode(tokens, nb)
        assert (dec.part == PART_FLOOR).sum() == n_faces[0]
        assert len(dec.triangles) == n_faces.sum()
        want = mesh.vertices[mesh.faces].reshape(-1, 3)
        u = nb.normalise(want)
        if (np.abs(u) > 1).any():  # a vertex beyond the box margin is clipped: skip
            continue
        d = np.abs(dec.triangles.reshape(-1, 3)[:, None] - want[None])
        assert (d <= tok.half_bin(nb) + 1e-6).all(axis=2).any(axis=1).all(), sid
        # and the footprint comes back where the building is, in metres
        ground = mesh.vertices[mesh.faces[mesh.face_type == 0]].reshape(-1, 3)
        assert box[:3] == pytest.approx(ground.min(axis=0), abs=1e-6)
        checked += 1
    assert checked >= 50


def test_crops_are_aligned(sample_dataset, samples) -> None:
    """The roof pixels of each crop coincide with the building's footprint: no offset, the
    footprint is covered, and the largest building matches closely."""
    from cityweaver.geometry import footprint

    meshes = _meshes_by_id(sorted(samples.glob("*.gml")))
    rows = []
    yy, xx = np.mgrid[0:64, 0:64]
    for _tok, _pl, img, has, box, sid, _nf in iter_samples(sample_dataset, "train"):
        assert has
        fp = footprint(meshes[sid])
        want = footprint_mask(fp, CropWindow.around(tuple(box[[0, 1, 3, 4]]), 0.1), 64)
        got = _roof_mask(img)
        inter, union = (got & want).sum(), (got | want).sum()
        # offset of the roof pixels' centroid from the footprint's, in crop pixels
        near = got & (np.hypot(xx - xx[want].mean(), yy - yy[want].mean()) < 20)
        rows.append((inter / union, inter / want.sum(), xx[near].mean() - xx[want].mean(),
                     yy[near].mean() - yy[want].mean(), fp.area))
    r = np.array(rows)
    assert np.median(r[:, 1]) >= 0.85  # the footprint is roof in the image (gsd 0.5 m)
    assert abs(r[:, 2].mean()) < 0.5 and abs(r[:, 3].mean()) < 0.5  # no systematic shift
    # small buildings get neighbours into their margin; the largest must match closely
    assert r[np.argmax(r[:, 4]), 0] >= 0.85
    assert np.median(r[:, 0]) >= 0.75


def test_load_split_collate_and_augment(sample_dataset) -> None:
    import torch

    train = load_split(sample_dataset, "train")
    assert isinstance(train, torch.utils.data.Dataset)
    s = train[0]
    assert s.tokens.dtype == torch.int64 and s.image.shape == (64, 64, 3)
    assert s.box.shape == (6,) and isinstance(s.id, str) and s.has_image
    batch = collate([train[i] for i in range(4)])
    assert batch["tokens"].shape[0] == 4 and batch["image"].shape == (4, 3, 64, 64)
    assert batch["loss_mask"][0, : s.prompt_len].sum() == 0
    assert batch["loss_mask"][0].sum() == len(s.tokens) - s.prompt_len
    aug = load_split(sample_dataset, "train", augment=True)
    tok = MeshTokenizer(128)
    for i in range(8):
        a = aug[i]
        assert a.tokens[0] == 1 and a.tokens[-1] == 2 and a.tokens[a.prompt_len - 1] == 3
        ids = a.tokens.numpy()
        coords = np.concatenate([ids[1: a.prompt_len - 1], ids[a.prompt_len: -1]])
        for axis in range(3):
            lo, hi = tok.axis_range(axis)
            c = coords[np.arange(len(coords)) % 3 == axis]
            assert ((c >= lo) & (c < hi)).all()


def test_rotation_is_applied_alike_to_mesh_and_image(sample_dataset) -> None:
    """A quarter turn: the floor comes back rotated, the image is np.rot90 of the original."""
    data = load_split(sample_dataset, "train")
    tok = data.tokenizer
    tokens, _pl, img, has, box, _sid, n_faces = data.raw(3)
    t2, _pl2, img2, box2 = rotate_sample(tok, tokens, box, img, has, n_faces, np.pi / 2)
    nb, nb2 = NormBox.from_array(box), NormBox.from_array(box2)
    cx, cy = nb.center_xy
    floor = tok.decode(tokens, nb).triangles[:n_faces[0]].reshape(-1, 2 + 1)
    floor2 = tok.decode(t2, nb2)
    f2 = floor2.triangles[floor2.part == PART_FLOOR].reshape(-1, 3)
    rot = np.stack([cx - (floor[:, 1] - cy), cy + (floor[:, 0] - cx), floor[:, 2]], axis=1)
    tol = tok.half_bin(nb).max() + tok.half_bin(nb2).max() + 1e-6
    d = np.abs(f2[:, None] - rot[None]).max(axis=2)
    assert (d.min(axis=1) <= tol).all()
    # square footprint bbox → same centre; image turned by a quarter (counter-clockwise)
    if abs((nb.xmax - nb.xmin) - (nb.ymax - nb.ymin)) < 0.5:
        diff = np.abs(img2.astype(int) - np.rot90(img).astype(int))[4:-4, 4:-4]
        assert np.median(diff) <= 8


def _floor_mask(tok, tokens, box, side) -> np.ndarray:
    """The decoded floor drawn into a crop window of ``side`` metres on the box centre."""
    import shapely

    nb = NormBox.from_array(box)
    dec = tok.decode(tokens, nb)
    fl = dec.triangles[dec.part == PART_FLOOR][..., :2]
    poly = shapely.union_all(shapely.polygons(np.concatenate([fl, fl[:, :1]], axis=1)))
    return footprint_mask(poly, CropWindow(*nb.center_xy, side), 64)


@pytest.mark.parametrize("mirror", [False, True])
def test_rotated_images_stay_aligned_with_rotated_meshes(sample_dataset, mirror) -> None:
    """For any angle, mirrored or not, the transformed image's roof pixels match the
    transformed floor as well as the untouched ones did (same scale: the window keeps the
    original side)."""
    data = load_split(sample_dataset, "train")
    tok = data.tokenizer
    before, after = [], []
    for i in range(0, len(data), 4):
        tokens, _pl, img, has, box, _sid, n_faces = data.raw(i)
        nb = NormBox.from_array(box)
        side = max(nb.xmax - nb.xmin, nb.ymax - nb.ymin) * 1.2
        m0, r0 = _floor_mask(tok, tokens, box, side), _roof_mask(img)
        for angle in (0.65, 2.0, 4.1):
            t2, _pl2, img2, box2 = rotate_sample(tok, tokens, box, img, has, n_faces, angle,
                                                 mirror=mirror)
            m1, r1 = _floor_mask(tok, t2, box2, side), _roof_mask(img2)
            before.append((m0 & r0).sum() / (m0 | r0).sum())
            after.append((m1 & r1).sum() / (m1 | r1).sum())
    before, after = np.array(before), np.array(after)
    assert np.median(after) >= np.median(before) - 0.03
    assert np.mean(after >= before - 0.1) >= 0.95


def _signed_volume(tok, tokens, box) -> float:
    t = tok.decode(tokens, NormBox.from_array(box)).triangles
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6)


def test_mirrored_sample_is_the_mirror_image_and_still_faces_out(sample_dataset) -> None:
    """Mirroring (angle 0) maps every floor vertex to x → 2·cx - x, flips the image's columns,
    and re-winds the triangles: a closed solid keeps its positive signed volume."""
    data = load_split(sample_dataset, "train")
    tok = data.tokenizer
    checked = 0
    for i in range(0, len(data), 3):
        tokens, _pl, img, has, box, _sid, n_faces = data.raw(i)
        t2, _pl2, img2, box2 = rotate_sample(tok, tokens, box, img, has, n_faces, 0.0,
                                             mirror=True)
        nb, nb2 = NormBox.from_array(box), NormBox.from_array(box2)
        v0, v1 = _signed_volume(tok, tokens, box), _signed_volume(tok, t2, box2)
        assert v0 > 0 and v1 == pytest.approx(v0, rel=0.05)
        cx = nb.center_xy[0]
        f0 = tok.decode(tokens, nb).triangles[:n_faces[0]].reshape(-1, 3)
        d2 = tok.decode(t2, nb2)
        f1 = d2.triangles[d2.part == PART_FLOOR].reshape(-1, 3)
        want = np.stack([2 * cx - f0[:, 0], f0[:, 1], f0[:, 2]], axis=1)
        tol = tok.half_bin(nb).max() + tok.half_bin(nb2).max() + 1e-6
        assert (np.abs(f1[:, None] - want[None]).max(axis=2).min(axis=1) <= tol).all()
        if has and abs((nb.xmax - nb.xmin) - (nb2.xmax - nb2.xmin)) < 1e-6:
            diff = np.abs(img2.astype(int) - img[:, ::-1].astype(int))[4:-4, 4:-4]
            assert np.median(diff) <= 8
        checked += 1
    assert checked >= 3


def test_same_building_twice_in_one_area_is_kept_once(tmp_path, samples) -> None:
    """Two releases of one mesh (same area, same ids) give each building once."""
    import shutil

    from cityweaver.data.build import BuildOptions, build_dataset

    one = samples / "51357382_bldg_6697_op.gml"
    (tmp_path / "r1").mkdir()
    (tmp_path / "r2").mkdir()
    shutil.copy(one, tmp_path / "r1" / one.name)
    shutil.copy(one, tmp_path / "r2" / "51357382_bldg_6697.gml")
    m = build_dataset([tmp_path / "r1", tmp_path / "r2"], tmp_path / "d",
                      BuildOptions(progress=False, validate="minimal"))
    assert m["counts"]["train"] + m["counts"]["val"] == 4
    assert m["skipped"]["duplicate"] == 4


def test_cli_dataset_and_errors(tmp_path, samples) -> None:
    from cityweaver.cli import main

    runner = CliRunner()
    one = str(samples / "51357382_bldg_6697_op.gml")
    r = runner.invoke(main, ["dataset", one, "-o", str(tmp_path / "ds"), "--bins", "64",
                             "--vocab", "unified", "-q"])
    assert r.exit_code == 2 and "--bins, --vocab: only for --kind mesh" in r.output
    assert not (tmp_path / "ds").exists()
    r = runner.invoke(main, ["dataset", one, "-o", str(tmp_path / "ds"), "--kind", "mesh",
                             "--bins", "64", "--vocab", "unified", "-q"])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["tokenizer"]["mode"] == "unified" and m["counts"]["train"] == 4
    assert m["counts"]["without_image"] == 4  # no --images: the model's "no image" input
    assert m["max_faces"] == (2048 - 3) // 9  # the default cap: what a 2048-token context holds
    # rebuilding replaces the old dataset in place; a shorter context lowers the cap
    r = runner.invoke(main, ["dataset", one, "-o", str(tmp_path / "ds"), "-q", "--max-len", "1024",
                             "--kind", "mesh"])
    assert r.exit_code == 0
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["tokenizer"]["mode"] == "axis" and m["max_faces"] == (1024 - 3) // 9
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    r = runner.invoke(main, ["dataset", one, "-o", str(tmp_path / "other")])
    assert r.exit_code == 2 and "not a cityweaver dataset" in r.output
    assert (tmp_path / "other" / "keep.txt").exists()
    r = runner.invoke(main, ["dataset", str(tmp_path / "missing.gml"), "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "missing.gml" in r.output
    r = runner.invoke(main, ["dataset", one, "-o", str(tmp_path / "y"), "--split", "0"])
    assert r.exit_code == 2
    assert not any(p.name.endswith(".part") for p in tmp_path.iterdir())


def test_corpus_cityjson_dataset(corpus, tmp_path) -> None:
    """CityJSON from three sources, one without a CRS, with tiles rendered from them."""
    from cityweaver.data.build import BuildOptions, build_dataset
    from cityweaver.imagery.render import render_ortho

    files = [corpus / "cityjson/rotterdam/rotterdam_subset.json",
             corpus / "cityjson/3dbag/tile_901_trimmed.jsonl",
             corpus / "cityjson/plateau/13103_minato-ku/japanese.city.json"]
    render_ortho(files, tmp_path / "t", gsd=0.5)
    m = build_dataset(files, tmp_path / "d", BuildOptions(images=str(tmp_path / "t"),
                                                           progress=False))
    per = m["counts"]["per_source"]
    assert set(per) == {"Rotterdam", "3DBAG", "PLATEAU"}
    assert per["PLATEAU"]["train"] + per["PLATEAU"]["val"] == 2
    assert m["counts"]["with_image"] == m["counts"]["train"] + m["counts"]["val"]
    assert sum(f["samples"] for f in m["sources"]) == m["counts"]["train"] + m["counts"]["val"]


def test_validator_errors_skip_buildings(corpus, tmp_path) -> None:
    """NRW tile 326_5726 has buildings with shell errors that repair does not mend (an open
    shell, 302, and a non-manifold one, 303; val3dity 2.6.0 agrees): the default ``shell``
    mode skips exactly those as invalid geometry, ``minimal`` keeps them. (Osaka 52350302,
    used before, has none: its 303s came from the validator's earcut, issue 21.)"""
    from cityweaver.data.build import BuildOptions, build_dataset

    src = [corpus / "citygml-de/nrw/LoD2_32_326_5726_1_NW.gml"]
    shell = build_dataset(src, tmp_path / "a", BuildOptions(progress=False))
    minimal = build_dataset(src, tmp_path / "b", BuildOptions(progress=False, validate="minimal"))
    skipped = shell["validation"]["error_codes_skipped"]
    assert skipped and all(300 <= int(c) < 1000 for c in skipped)
    def n(m):
        return m["counts"]["train"] + m["counts"]["val"]
    extra = shell["skipped"]["invalid_geometry"] - minimal["skipped"]["invalid_geometry"]
    assert extra > 0 and n(minimal) - n(shell) == extra
    assert "validate" in shell["invalid_geometry_check"]


def test_overlapping_parts_are_not_fatal_in_shell_mode(corpus) -> None:
    """601 (two BuildingParts overlapping, by millimetres in Vienna's data) does not skip a
    building in the default ``shell`` mode, whose fatal codes are the shell and solid errors
    3xx-4xx only; ``strict`` still skips it."""
    from cityweaver.data.samples import fatal_codes, validation_codes
    from cityweaver.io.inputs import open_buildings
    from cityweaver.quality.validate import validate_features

    assert fatal_codes([102, 204, 302, 303, 405, 601, 1001], "shell") == [302, 303, 405]
    assert fatal_codes([601], "strict") == [601] and fatal_codes([601], "minimal") == []
    feats = list(open_buildings([corpus / "cityjson/vienna/vienna.jsonl"]))
    only_601 = [f for f, r in zip(feats, validate_features(feats), strict=True)
                if r is not None and {c for c in r.codes if c < 1000} == {601}]
    assert len(only_601) >= 5
    codes = validation_codes(only_601[0])  # what the dataset build asks, one building
    assert 601 in codes and fatal_codes(codes, "shell") == []


def test_face_cap_follows_the_model_context(samples) -> None:
    """The triangle cap is what the model's context holds (BOS + 9 a triangle + SEP + EOS),
    counted on the triangles the tokenizer keeps; --max-faces can only lower it."""
    from cityweaver.data.samples import MAX_LEN, face_cap, prepare
    from cityweaver.model.transformer import ModelConfig

    assert ModelConfig().max_len == MAX_LEN
    assert face_cap(None) == (MAX_LEN - 3) // 9 == 227
    assert face_cap(200) == 200 and face_cap(10_000) == 227
    assert face_cap(None, 4096) == 454 and face_cap(300, 4096) == 300  # the base config
    tok = MeshTokenizer(128)
    def kept_of(m):
        return int(tok.encode_mesh(m).n_groups.sum())
    mesh = max((m for m in _meshes_by_id(sorted(samples.glob("*.gml"))).values()
                if kept_of(m) <= 227), key=lambda m: len(m.faces))
    kept = kept_of(mesh)
    prep = prepare(mesh, tok, kept)
    assert not isinstance(prep, str) and len(prep.tokens) == 3 + 9 * kept <= MAX_LEN
    assert prepare(mesh, tok, kept - 1) == "too_many_faces"


def test_open_nrw_shells_are_repaired_into_samples(corpus, tmp_path) -> None:
    """NRW solids with T-junctions (302) become samples once repaired; the manifest lists
    every repaired building, and every building read is still a sample or a counted skip."""
    from cityweaver.data.build import BuildOptions, build_dataset

    src = [corpus / "citygml-de/nrw/LoD2_32_364_5650_1_NW.gml"]
    m = build_dataset(src, tmp_path / "d", BuildOptions(progress=False))
    r = m["repairs"]
    assert r["buildings"] >= 30 and r["t_junction_vertices"] > r["buildings"]
    assert r["buildings_per_source"] == {"NRW": r["buildings"]} == {"NRW": len(r["repaired"])}
    assert r["tried"] == r["buildings"] + sum(r["not_repaired"].values())
    assert sum(r["error_codes_repaired"].values()) >= r["buildings"]
    n = m["counts"]["train"] + m["counts"]["val"]
    assert m["counts"]["buildings_read"] == n + sum(m["skipped"].values())
    assert m["skipped"]["invalid_geometry"] == sum(r["not_repaired"].values())
    ids = {str(i) for sp in ("train", "val") for s in m["shards"][sp]
           for i in read_shard(tmp_path / "d" / s["file"])["id"]}
    assert {e["id"] for e in r["repaired"]} <= ids
