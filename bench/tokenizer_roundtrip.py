"""Tokenizer round trip over whole corpus folders: how far decode(encode(m)) lands from m.

    python bench/tokenizer_roundtrip.py ../shared/corpus/plateau ../shared/corpus/cityjson

Prints, per source, the LoD2 buildings, the worst vertex error in half-bins (≤ 1 means within
half a bin on every axis), the share of buildings with a vertex outside the box margin (roof
overhangs beyond the footprint by more than 2.6 % of the extent: clipped) and the triangles
dropped as degenerate after quantisation.
"""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np

from cityweaver.data.tokenizer import MeshTokenizer
from cityweaver.errors import InputError
from cityweaver.geo.areas import source_label
from cityweaver.geometry import mesh_from_feature
from cityweaver.io.files import expand_inputs
from cityweaver.io.inputs import open_buildings


def worst_error(tok: MeshTokenizer, mesh) -> tuple[float, bool, int, int]:
    """(max error / half-bin over kept vertices, clipped?, dropped, triangles)."""
    enc = tok.encode_mesh(mesh)
    tris = mesh.vertices[mesh.faces]
    clipped = bool((np.abs(enc.box.normalise(tris)) > 1.0).any())
    dec = tok.decode(enc.ids, enc.box)
    got = dec.triangles.reshape(-1, 3)
    want = tris.reshape(-1, 3)
    half = tok.half_bin(enc.box)
    worst = 0.0
    for a in range(0, len(got), 2048):  # nearest input vertex per decoded vertex, in half-bins
        d = (np.abs(got[a:a + 2048, None] - want[None]) / half).max(axis=2)
        worst = max(worst, float(d.min(axis=1).max()))
    return worst, clipped, enc.dropped, len(tris)


def main(paths: list[str]) -> None:
    tok = MeshTokenizer(128)
    rows: dict[str, list[tuple[float, bool, int, int]]] = defaultdict(list)
    for path in expand_inputs(paths):
        try:
            for f in open_buildings([path]):
                m = mesh_from_feature(f, min_lod=2)
                if m is not None and len(m.faces):
                    rows[source_label(path)].append(worst_error(tok, m))
        except InputError as e:
            print(f"skipped {e}", file=sys.stderr)
    for src, r in sorted(rows.items()):
        a = np.array(r, dtype=float)
        inside = a[a[:, 1] == 0]
        print(f"{src:12s} {len(a):5d} LoD2 buildings; unclipped {len(inside)}: worst error "
              f"{inside[:, 0].max() if len(inside) else float('nan'):.3f} half-bins; clipped "
              f"(overhang) {a[:, 1].mean():.1%}; degenerate dropped {int(a[:, 2].sum())} of "
              f"{int(a[:, 3].sum())} triangles")


if __name__ == "__main__":
    main(sys.argv[1:] or ["../shared/corpus/plateau", "../shared/corpus/cityjson"])
