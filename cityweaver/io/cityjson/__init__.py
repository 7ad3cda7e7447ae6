"""CityJSON 2.0 (and 1.x, upgraded on read) and CityJSONSeq: reader, writer, schema checks."""

from cityweaver.io.cityjson.reader import read_cityjson
from cityweaver.io.cityjson.writer import CityJSONWriter, write_stream

__all__ = ["CityJSONWriter", "read_cityjson", "write_stream"]
