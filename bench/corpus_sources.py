"""The shared corpus's folders by source, for the bench scripts (the library knows no corpus)."""

from __future__ import annotations

from pathlib import Path

# source name -> glob patterns under the corpus folder
SOURCES: dict[str, list[str]] = {
    "plateau": ["plateau/*/*.gml"],
    "plateau-cityjson": ["cityjson/plateau/*/*.json"],
    "rotterdam": ["cityjson/rotterdam/*.json"],
    "3dbag": ["cityjson/3dbag/5870_ext.jsonl", "cityjson/3dbag/tile_901_trimmed.jsonl"],
    "denhaag": ["cityjson/denhaag/*.json*"],
    "vienna": ["cityjson/vienna/*.jsonl"],
    "zurich": ["cityjson/zurich/*.json"],
    "nrw": ["citygml-de/nrw/*.gml"],
}


def source_files(corpus: Path, source: str) -> list[Path]:
    return sorted(p for pat in SOURCES[source] for p in corpus.glob(pat))
