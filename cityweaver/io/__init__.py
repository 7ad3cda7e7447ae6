"""Reading and writing buildings: the feature stream, input discovery, atomic writes, and the
CityGML (:mod:`.citygml`) and CityJSON (:mod:`.cityjson`) formats."""
