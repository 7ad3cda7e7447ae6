"""Training augmentation: a sample rotated about z and mirrored, mesh and image alike."""

from __future__ import annotations

import numpy as np
from PIL import Image

from cityweaver.data.tokenizer import GROUND, OTHER, ROOF, WALL, MeshTokenizer, NormBox


def rotate_sample(tok: MeshTokenizer, tokens: np.ndarray, box: np.ndarray, image: np.ndarray,
                  has_image: bool, n_faces: np.ndarray, angle: float, margin: float = 0.1,
                  mirror: bool = False) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Rotate a sample by ``angle`` (radians, counter-clockwise) about the box centre, after
    mirroring it (x → -x about the centre) when ``mirror``.

    The mesh is decoded, transformed and re-encoded (new box from the transformed floor); the
    image is mirrored and rotated the same way about its centre and shifted so its centre is
    the new box centre, keeping its original scale (metres per pixel). Mirroring doubles the
    distinct shapes the model sees (rotation alone left it memorising the training
    buildings); triangles are re-wound so that faces still point outwards.
    """
    nb = NormBox.from_array(box)
    dec = tok.decode(tokens, nb)
    cx, cy = nb.center_xy
    c, s = np.cos(angle), np.sin(angle)
    t = dec.triangles.copy()
    if mirror:
        t[..., 0] = 2 * cx - t[..., 0]
        t = t[:, [0, 2, 1]]
        image = np.ascontiguousarray(image[:, ::-1]) if has_image else image
    x, y = t[..., 0] - cx, t[..., 1] - cy
    t[..., 0], t[..., 1] = cx + c * x - s * y, cy + s * x + c * y
    nf, nw, nr, no = (int(v) for v in n_faces)
    types = np.concatenate([np.full(nf, GROUND), np.full(nw, WALL), np.full(nr, ROOF),
                            np.full(no, OTHER)])
    if len(types) != len(t):  # older shards or a mismatch: classify the body as roof
        types = np.where(dec.part == 0, GROUND, ROOF)
    enc = tok.encode_triangles(t, types)
    if has_image:
        image = _rotate_image(image, angle, nb, enc.box, margin)
    return enc.ids, enc.prompt_len, image, enc.box.to_array()


def _rotate_image(image: np.ndarray, angle: float, old: NormBox, new: NormBox,
                  margin: float) -> np.ndarray:
    size = image.shape[0]
    side = max(old.xmax - old.xmin, old.ymax - old.ymin, 1e-3) * (1 + 2 * margin)
    px = side / size
    (ox, oy), (nx, ny) = old.center_xy, new.center_xy
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    fill = tuple(int(v) for v in np.median(border, axis=0))  # the ground around the building
    out = Image.fromarray(image).rotate(np.degrees(angle), resample=Image.Resampling.BILINEAR,
                                        translate=(-(nx - ox) / px, (ny - oy) / px),
                                        fillcolor=fill)
    return np.asarray(out)
