"""One way to open a folder of aerial images as a tile source, whatever kind it holds.

A folder with ``{z}/{x}/{y}.{png,jpg}`` zoom-level sub-folders is an XYZ web-map pyramid
(:class:`cityweaver.imagery.xyz.XYZTiles`, EPSG:3857, one zoom level: ``zoom`` or the highest
present), and so is one zoom level's own folder (``xyz/18``: zoom 18); any other folder is
indexed image by image (:class:`cityweaver.imagery.tiles.TileIndex`: world files, GeoTIFF,
mesh-code names). Crops read either through the same
:class:`cityweaver.imagery.tiles.TileSource` interface.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cityweaver.errors import InputError
from cityweaver.imagery.tiles import TileIndex, TileSource
from cityweaver.imagery.xyz import XYZTiles, is_xyz_folder


def open_tiles(folder: str | Path, crs: Any = None, zoom: int | None = None,
               warn: bool = True) -> TileSource:
    """The tile source over ``folder``. ``crs``: the CRS of world-file images without a
    ``.prj`` (not used by XYZ folders, which are EPSG:3857); ``zoom``: the XYZ level to read
    (an error for a folder that is not XYZ)."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError("not a folder of image tiles", str(root))
    if is_xyz_folder(root):
        return XYZTiles(root, zoom=zoom, warn=warn)
    level = root.resolve().name
    if level.isdigit() and is_xyz_folder(root.resolve().parent):  # a zoom level's folder
        if zoom is not None and zoom != int(level):
            raise InputError(f"--zoom {zoom} names another level than the folder given "
                             f"(zoom {level})", str(root))
        return XYZTiles(root.resolve().parent, zoom=int(level), warn=warn)
    if zoom is not None:
        raise InputError("--zoom is for {z}/{x}/{y} tile folders, and this folder holds none",
                         str(root))
    return TileIndex(root, crs=crs, warn=warn)


__all__ = ["open_tiles"]
