"""CityGML 1.0 / 2.0 input (PLATEAU with the uro ADE, AdV/NRW, Den Haag, ...), streaming."""

from cityweaver.io.citygml.reader import CityGMLStream, read_citygml

__all__ = ["CityGMLStream", "read_citygml"]
