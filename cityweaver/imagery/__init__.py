"""Aerial imagery: a tile index over a folder (world files, GeoTIFF, mesh-code names), per-building
crops reprojected and stitched across tiles, and the stand-in orthophoto renderer.

Nothing heavy is imported here; import the submodules (:mod:`.tiles`, :mod:`.crop`,
:mod:`.render`).
"""
