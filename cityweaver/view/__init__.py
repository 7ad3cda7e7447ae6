"""``cityweaver view``: one self-contained HTML page that shows buildings in 3D.

The page opens from disk with no server and no network: the buildings are triangulated here
(:mod:`cityweaver.view.scene`), classified into legend colours per attribute
(:mod:`cityweaver.view.legend`), packed into gzip-compressed typed arrays
(:mod:`cityweaver.view.payload`) and written with a vendored three.js bundle and the viewer's
own script into one file (:mod:`cityweaver.view.page`). Validator findings and evaluation
rows come from reports (:mod:`cityweaver.view.reports`), the ground image from the tiles
(:mod:`cityweaver.view.ground`).
"""

from __future__ import annotations
