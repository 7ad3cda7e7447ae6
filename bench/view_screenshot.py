"""The README's picture: a ``cityweaver view`` page in headless Chromium, saved as a PNG.

    cityweaver generate data/samples/osaka_51357382.city.json --images data/samples/tiles \
        -o gen.city.json
    cityweaver view gen.city.json --images data/samples/tiles -o osaka.html
    python bench/view_screenshot.py osaka.html docs/view_osaka.png \
        --select bldg_cd6f15ce-1a74-418a-8df4-d1cfde1fe703 --zoom 10 --size 880x560

``--select`` clicks the building (as a user would: at its position on screen) so the panel
shows; ``--zoom`` first brings the camera to it (that many times its size away).
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

from PIL import Image

from cityweaver.view.browser import Browser


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("page")
    ap.add_argument("png")
    ap.add_argument("--select", default=None, help="building id to click")
    ap.add_argument("--zoom", type=float, default=None, help="look at --select from this close")
    ap.add_argument("--size", default="960x600")
    ap.add_argument("--colors", type=int, default=256,
                    help="palette size of the PNG (0: full colour)")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    with Browser(w, h, timeout=120) as b:
        b.open(args.page)
        if args.select:
            bid = json.dumps(args.select)
            if args.zoom:
                b.evaluate(f"window.cwView.focus({bid}, null, {args.zoom})")
            b.evaluate("window.cwView.renderNow(); 1")
            pos = b.evaluate(f"window.cwView.screenPositionOf({bid})")
            if pos is None or b.evaluate(f"window.cwView.pickAt({pos['x']}, {pos['y']})") != (
                    args.select):
                raise SystemExit(f"{args.select} cannot be clicked from this view")
            b.click(pos["x"], pos["y"])
        b.evaluate("new Promise(r => requestAnimationFrame(() => r(1)))")
        if b.errors:
            raise SystemExit(f"errors in the page: {b.errors}")
        img = Image.open(io.BytesIO(b.screenshot())).convert("RGB")
    if args.colors:  # octree keeps the few legend colours that median cut merges away
        img = img.quantize(args.colors, method=Image.Quantize.FASTOCTREE)
    img.save(args.png, optimize=True)
    print(f"{args.png}: {Path(args.png).stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
