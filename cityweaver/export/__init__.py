"""Outputs GIS people open: building footprints with their attributes (GeoPackage, GeoJSON,
through pyogrio / GDAL) and building meshes (glTF binary through trimesh, Wavefront OBJ).

Nothing heavy is imported here; import :mod:`.footprints` or :mod:`.meshes`.
"""
