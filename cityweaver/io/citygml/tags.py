"""CityGML namespaces and element tag names, split once per distinct tag (cached).

lxml gives tags as ``{namespace}local``; the reader and the converters ask for either half of
the same few dozen tags millions of times, so each tag is split once.
"""

from __future__ import annotations

CITYGML_VERSIONS = ("1.0", "2.0")
CORE_NS = [f"http://www.opengis.net/citygml/{v}" for v in CITYGML_VERSIONS]
BLDG_NS = {f"http://www.opengis.net/citygml/building/{v}" for v in CITYGML_VERSIONS}
GEN_NS = {f"http://www.opengis.net/citygml/generics/{v}" for v in CITYGML_VERSIONS}
APP_NS = [f"http://www.opengis.net/citygml/appearance/{v}" for v in CITYGML_VERSIONS]

_SPLIT: dict[str, tuple[str, str]] = {}  # tag → (namespace, local name); few distinct tags


def split_tag(tag: str) -> tuple[str, str]:
    try:
        return _SPLIT[tag]
    except KeyError:
        ns, _, local = tag[1:].rpartition("}") if tag.startswith("{") else ("", "", tag)
        _SPLIT[tag] = (ns, local)
        return ns, local


def local_name(tag: str) -> str:
    try:
        return _SPLIT[tag][1]
    except KeyError:
        return split_tag(tag)[1]


def namespace(tag: str) -> str:
    return split_tag(tag)[0]

