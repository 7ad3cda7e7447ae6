"""cityweaver: Japanese 3D city models, from PLATEAU CityGML to generated LoD2.0 buildings."""

__version__ = "0.7.0"
