"""MeshTokenizer: format, round trip within half a bin, axis ranges, order invariance."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cityweaver.data.tokenizer import (
    BOS,
    EOS,
    GROUND,
    N_SPECIAL,
    PART_FLOOR,
    PART_GENERATED,
    ROOF,
    SEP,
    WALL,
    MeshTokenizer,
    NormBox,
)


def _box_house(w: float = 10.0, d: float = 6.0, h: float = 5.0, ridge: float = 3.0,
               x0: float = 1000.0, y0: float = 2000.0, z0: float = 30.0):
    """A gabled house as triangles + face types, in metres at a real-looking position."""
    v = np.array([[0, 0, 0], [w, 0, 0], [w, d, 0], [0, d, 0],
                  [0, 0, h], [w, 0, h], [w, d, h], [0, d, h],
                  [0, d / 2, h + ridge], [w, d / 2, h + ridge]], float) + [x0, y0, z0]
    tris = [(0, 2, 1), (0, 3, 2),  # ground, facing down
            (0, 1, 5), (0, 5, 4), (1, 2, 6), (1, 6, 5), (2, 3, 7), (2, 7, 6), (3, 0, 4),
            (3, 4, 7), (4, 5, 9), (4, 9, 8), (7, 9, 6), (7, 8, 9),  # walls (front/back long)
            (0, 4, 8), (5, 1, 9), (6, 9, 1), (3, 8, 4), (3, 7, 8)]  # gable ends (walls)
    types = [GROUND] * 2 + [WALL] * 8 + [ROOF] * 4 + [WALL] * 5
    return v[np.array(tris)], np.array(types)


def _check_roundtrip(tok: MeshTokenizer, tris: np.ndarray, types: np.ndarray) -> None:
    enc = tok.encode_triangles(tris, types)
    dec = tok.decode(enc.ids, enc.box)
    assert len(dec.triangles) + enc.dropped == len(tris)
    half = tok.half_bin(enc.box) + 1e-9
    got = dec.triangles.reshape(-1, 3)
    want = tris.reshape(-1, 3)
    # every decoded vertex is within half a bin (per axis) of an input vertex and vice versa
    d = np.abs(got[:, None, :] - want[None, :, :])
    assert (d <= half).all(axis=2).any(axis=1).all()
    if enc.dropped == 0:
        assert (d <= half).all(axis=2).any(axis=0).all()
    n_floor = int((types == GROUND).sum())
    assert (dec.part == PART_FLOOR).sum() <= n_floor


def test_format_and_vocab() -> None:
    tok = MeshTokenizer(bins=128)
    assert tok.vocab_size == 4 + 3 * 128
    assert MeshTokenizer(bins=64, mode="unified").vocab_size == 4 + 64
    tris, types = _box_house()
    ids, prompt_len, box = tok.encode_triangles(tris, types)[:3]
    assert ids[0] == BOS and ids[-1] == EOS and ids[prompt_len - 1] == SEP
    assert prompt_len == 1 + 9 * 2 + 1
    assert (len(ids) - prompt_len - 1) == 9 * (len(tris) - 2)
    assert ids.dtype == np.int64
    # box from the footprint: ground at zmin, normalised ground at -0.95
    assert box.zmin == pytest.approx(30.0) and box.zmax == pytest.approx(38.0)
    assert box.normalise(np.array([1000.0, 2000.0, 30.0])) == pytest.approx([-0.95] * 3)
    assert NormBox.from_array(box.to_array()) == box
    dec = tok.decode(ids, box.to_array())
    assert (dec.part == PART_FLOOR).sum() == 2 and (dec.part == PART_GENERATED).sum() == 17
    # floors decode facing down
    f = dec.triangles[dec.part == PART_FLOOR]
    n = np.cross(f[:, 1] - f[:, 0], f[:, 2] - f[:, 0])
    assert (n[:, 2] < 0).all()


def test_decode_tolerates_generated_sequences() -> None:
    tok = MeshTokenizer(bins=32)
    tris, types = _box_house()
    enc = tok.encode_triangles(tris, types)
    full = tok.decode(enc.ids, enc.box)
    cut = tok.decode(np.concatenate([enc.ids[:-5], [0, 0, 0]]), enc.box)  # cut, padded
    assert len(cut.triangles) == len(full.triangles) - 1
    wrong = enc.ids.copy()
    wrong[enc.prompt_len] = tok.axis_range(2)[0]  # a z token where x belongs
    assert len(tok.decode(wrong, enc.box).triangles) == len(full.triangles) - 1


def test_encode_prompt_matches_training_prompt() -> None:
    tok = MeshTokenizer()
    tris, types = _box_house()
    enc = tok.encode_triangles(tris, types)
    fp = shapely.box(1000.0, 2000.0, 1010.0, 2006.0)
    ids, box = tok.encode_prompt(fp, ground_z=30.0, height=8.0)
    assert box == enc.box
    assert ids[-1] == SEP and len(ids) == enc.prompt_len
    # the same footprint: same set of floor triangles once decoded (triangulations may differ)
    dec = tok.decode(ids, box)
    area = 0.5 * np.abs(np.cross(dec.triangles[:, 1] - dec.triangles[:, 0],
                                 dec.triangles[:, 2] - dec.triangles[:, 0])[:, 2]).sum()
    assert area == pytest.approx(60.0, rel=0.02)
    tri_ids, _ = tok.encode_prompt(tris[:2, :, :2], 30.0, 8.0)
    assert np.array_equal(tri_ids, enc.ids[: enc.prompt_len])


def _random_mesh(draw) -> tuple[np.ndarray, np.ndarray]:
    k = draw(st.integers(1, 40))
    scale = draw(st.floats(0.5, 200.0))
    origin = draw(hnp.arrays(np.float64, 3, elements=st.floats(-1e5, 1e5)))
    pts = draw(hnp.arrays(np.float64, (k, 3, 3), elements=st.floats(0.0, 1.0)))
    types = draw(hnp.arrays(np.int64, k, elements=st.sampled_from([GROUND, WALL, ROOF, 3])))
    return pts * scale + origin, types


meshes = st.composite(_random_mesh)


@settings(max_examples=150, deadline=None)
@given(meshes(), st.sampled_from([8, 64, 128, 256]), st.sampled_from(["axis", "unified"]))
def test_roundtrip_within_half_bin(mesh, bins: int, mode: str) -> None:
    tris, types = mesh
    tok = MeshTokenizer(bins=bins, mode=mode)
    # the box spans all vertices, so nothing is clipped: the bound is exactly half a bin
    z0 = tris[..., 2].min()
    box = NormBox.from_footprint(tris[..., :2].reshape(-1, 2), z0, tris[..., 2].max() - z0)
    tris = np.clip(tris, box.lo, box.hi)
    enc = tok.encode_triangles(tris, types, box)
    dec = tok.decode(enc.ids, enc.box)
    assert len(dec.triangles) + enc.dropped == len(tris)
    half = tok.half_bin(box) + 1e-9 * (1 + np.abs(box.hi))
    d = np.abs(dec.triangles.reshape(-1, 3)[:, None] - tris.reshape(-1, 3)[None])
    assert (d <= half).all(axis=2).any(axis=1).all()


@settings(max_examples=150, deadline=None)
@given(meshes(), st.randoms(use_true_random=False))
def test_invariant_to_face_order(mesh, rnd) -> None:
    tris, types = mesh
    tok = MeshTokenizer(bins=64)
    perm = list(range(len(tris)))
    rnd.shuffle(perm)
    shift = np.array([rnd.randrange(3) for _ in perm])
    rolled = np.stack([np.roll(t, -s, axis=0) for t, s in zip(tris[perm], shift, strict=True)])
    a = tok.encode_triangles(tris, types)
    b = tok.encode_triangles(rolled, types[perm])
    assert np.array_equal(a.ids, b.ids) and a.prompt_len == b.prompt_len


@settings(max_examples=100, deadline=None)
@given(meshes(), st.sampled_from([16, 128]))
def test_axis_ranges(mesh, bins: int) -> None:
    tris, types = mesh
    tok = MeshTokenizer(bins=bins)
    enc = tok.encode_triangles(tris, types)
    coords = np.concatenate([enc.ids[1: enc.prompt_len - 1], enc.ids[enc.prompt_len: -1]])
    assert len(coords) % 9 == 0
    axes = np.arange(len(coords)) % 3
    for axis in range(3):
        lo, hi = tok.axis_range(axis)
        c = coords[axes == axis]
        assert ((c >= lo) & (c < hi)).all()
    assert (coords >= N_SPECIAL).all() and (coords < tok.vocab_size).all()
    assert (enc.ids[1:-1] != BOS).all() and (enc.ids[:-1] != EOS).all()


def test_corpus_lod2_roundtrip(corpus) -> None:
    """Every LoD2 building of a sample of corpus files decodes within half a bin per axis."""
    from cityweaver.geometry import mesh_from_feature
    from cityweaver.io.inputs import open_buildings

    files = ["cityjson/rotterdam/rotterdam_subset.json", "cityjson/denhaag/DH_01_subs.city.json",
             "cityjson/3dbag/tile_901_trimmed.jsonl",
             "cityjson/plateau/13103_minato-ku/japanese.city.json"]
    tok = MeshTokenizer(bins=128)
    n = clipped = 0
    for name in files:
        for feature in open_buildings([corpus / name]):
            mesh = mesh_from_feature(feature, min_lod=2)
            if mesh is None or not len(mesh.faces):
                continue
            tris = mesh.vertices[mesh.faces]
            enc = tok.encode_mesh(mesh)
            u = enc.box.normalise(tris)
            inside = (np.abs(u) <= 1.0).all(axis=(1, 2))
            clipped += int((~inside).sum())
            dec = tok.decode(enc.ids, enc.box)
            assert len(dec.triangles) + enc.dropped == len(tris)
            half = tok.half_bin(enc.box) + 1e-6
            got = dec.triangles.reshape(-1, 3)
            want = tris[inside].reshape(-1, 3)
            if len(want) == len(tris.reshape(-1, 3)):  # no overhang beyond the box margin
                d = np.abs(got[:, None] - want[None])
                assert (d <= half).all(axis=2).any(axis=1).all(), feature.id
            n += 1
    assert n >= 50
