"""CityJSON 2.0 in memory (one Feature per building), readers, writers and schema checks."""

from cityweaver.io.features import Feature, FeatureStream, ListStream
from cityweaver.io.cityjson.reader import read_cityjson
from cityweaver.io.cityjson.writer import CityJSONWriter, write_stream

__all__ = ["CityJSONWriter", "Feature", "FeatureStream", "ListStream", "read_cityjson", "write_stream"]
