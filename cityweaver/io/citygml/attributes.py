"""Thematic attributes of CityGML buildings (core, bldg, gen, PLATEAU uro ADE) → CityJSON.

Naming follows what CityJSON users of PLATEAU data expect: CityGML core/bldg properties keep
their names (``measuredHeight``, ``storeysAboveGround``, ``usage`` ...), generic attributes
their ``name``, and uro properties are kept as ``uro:<property>`` with nested objects as dicts
(repeated properties become lists). uro 1.4 names (``buildingDetails``, ``extendedAttribute``)
are normalised to the uro 2.0+ names so one key means one thing across releases.
PLATEAU's ``-9999`` "no value" becomes null. Coded values are decoded with the dataset's code
lists when available: the label goes under the key and the code under ``<key>_code``.
"""

from __future__ import annotations

import re
from typing import Any

from lxml import etree

from cityweaver.io.citygml.codelists import CodelistResolver

GEN_TYPES = {"stringAttribute": str, "intAttribute": int, "doubleAttribute": float,
             "measureAttribute": float, "dateAttribute": str, "uriAttribute": str}
BLDG_INT = {"storeysAboveGround", "storeysBelowGround", "yearOfConstruction",
            "yearOfDemolition"}
BLDG_FLOAT = {"measuredHeight"}
BLDG_CODED = {"class", "function", "usage", "roofType"}
BLDG_LIST = {"storeyHeightsAboveGround", "storeyHeightsBelowGround"}
URO_ALIASES = {"buildingDetails": "buildingDetailAttribute",
               "extendedAttribute": "keyValuePairAttribute"}
NO_VALUE = -9999
# PLATEAU's product specification codes "unknown" as 9999 storeys and year 0001.
UNKNOWN = {"storeysAboveGround": 9999, "storeysBelowGround": 9999, "yearOfConstruction": 1,
           "yearOfDemolition": 1}
_URO_KEYS: dict[str, str] = {}  # uro property tag → output key
ELEMENTS = etree.Element  # as an iterchildren() tag filter: elements only
_NUM = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"[+-]?\d+")  # compiled once: re.fullmatch(str) pays a cache lookup per call


_LOCAL: dict[str, str] = {}


def _local(tag: str) -> str:
    try:
        return _LOCAL[tag]
    except KeyError:
        return _LOCAL.setdefault(tag, tag.rsplit("}", 1)[-1])


def _ns(tag: str) -> str:
    return tag[1:].split("}", 1)[0] if tag.startswith("{") else ""


def _uro_key(tag: str) -> str:
    """``{...uro...}buildingDetails`` → ``uro:buildingDetailAttribute`` (cached per tag)."""
    name = _local(tag)
    return _URO_KEYS.setdefault(tag, "uro:" + URO_ALIASES.get(name, name))


def is_uro(ns: str) -> bool:
    return "/iur/uro/" in ns


class AttributeReader:
    """Converts property elements to attribute values; counts what it decodes."""

    def __init__(self, codelists: CodelistResolver | None, stats: dict[str, Any]):
        self.codelists = codelists
        self.stats = stats

    # scalars ----------------------------------------------------------------------------
    def scalar(self, el: etree._Element, key: str, out: dict[str, Any],
               kind: type | None = None) -> None:
        """Put the typed text value of ``el`` (decoded if coded) into ``out[key]``."""
        text = (el.text or "").strip()
        code_space = el.get("codeSpace")
        if code_space is not None:
            label = self.codelists.label(code_space, text) if self.codelists else None
            if label is not None:
                self.stats["attributes_decoded"] += 1
                _put(out, key, label)
                _put(out, key + "_code", text)
                return
            _put(out, key, text)
            return
        hint = el.get("uom") is not None
        value = _TYPED.get((text, kind, hint), _MISS)  # the memo hit inlined (hot)
        _put(out, key, _typed(text, kind, hint) if value is _MISS else value)

    # generic attributes -----------------------------------------------------------------
    def generic(self, el: etree._Element, out: dict[str, Any]) -> None:
        kind = _local(el.tag)
        name = el.get("name") or kind
        if kind == "genericAttributeSet":
            inner: dict[str, Any] = {}
            for child in el:
                if isinstance(child.tag, str) and _local(child.tag) in GEN_TYPES | {
                        "genericAttributeSet": None}:
                    self.generic(child, inner)
            _put(out, name, inner)
            return
        # first child named value, any namespace (what find("{*}value") does, without the
        # path machinery: this runs for every generic attribute)
        value = next((c for c in el if isinstance(c.tag, str) and _local(c.tag) == "value"),
                     None)
        if value is None:
            return
        self.scalar(value, name, out, GEN_TYPES.get(kind, str))

    # uro ---------------------------------------------------------------------------------
    def uro(self, prop: etree._Element, out: dict[str, Any]) -> None:
        """A uro property: scalar, or the object it holds as a dict (recursively)."""
        tag = prop.tag
        key = _URO_KEYS.get(tag) or _uro_key(tag)
        if len(prop) == 0:
            self.scalar(prop, key, out)
            return
        # elements only, filtered in C (no tag string per child just to skip comments)
        children = list(prop.iterchildren(ELEMENTS))
        value: dict[str, Any] = {}
        if len(children) == 1:
            cls = _local(children[0].tag)
            if cls[:1].isupper():
                name = _local(tag)
                if cls.lower() != name.lower() and name not in URO_ALIASES:
                    value["type"] = "uro:" + cls
                children = list(children[0].iterchildren(ELEMENTS))
        for c in children:
            self.uro(c, value)
        _put(out, key, value)

    # bldg / core ---------------------------------------------------------------------------
    def bldg(self, el: etree._Element, out: dict[str, Any]) -> bool:
        """Known bldg/core thematic properties; False if ``el`` is not one of them."""
        name = _local(el.tag)
        if name in BLDG_INT:
            self.scalar(el, name, out, int)
            if out.get(name) == UNKNOWN.get(name):
                out[name] = None
        elif name in BLDG_FLOAT:
            self.scalar(el, name, out, float)
        elif name in BLDG_CODED:
            self.scalar(el, name, out, str)
        elif name in BLDG_LIST:
            vals = [_typed(v, float, True) for v in (el.text or "").split()]
            out[name] = vals
        elif name in ("creationDate", "terminationDate", "relativeToTerrain",
                      "relativeToWater"):
            out[name] = (el.text or "").strip()
        elif name == "externalReference":
            ref = {_local(c.tag): (c.text or "").strip() for c in el.iter()
                   if isinstance(c.tag, str) and c is not el and len(c) == 0}
            _put(out, "externalReference", ref)
        else:
            return False
        return True


_TYPED: dict[tuple[str, type | None, bool], Any] = {}  # (text, kind, hint) → value
_TYPED_MAX = 1 << 16
_MISS = object()


def _typed(text: str, kind: type | None, numeric_hint: bool = False) -> Any:
    """Text → int/float/str; PLATEAU's -9999 → None.

    Memoised: attribute texts repeat all file long (codes, ranks, "-9999", years), and a
    dict hit is several times cheaper than the regex checks. Values are immutable, so
    sharing them between buildings is safe; the table is emptied when it gets large.
    """
    key = (text, kind, numeric_hint)
    try:
        return _TYPED[key]
    except KeyError:
        pass
    if len(_TYPED) >= _TYPED_MAX:
        _TYPED.clear()
    value = _TYPED[key] = _convert(text, kind, numeric_hint)
    return value


def _convert(text: str, kind: type | None, numeric_hint: bool) -> Any:
    """The uncached conversion of :func:`_typed`."""
    if kind is None:
        if not _NUM.match(text) or (len(text) > 1 and text.lstrip("+-")[:1] == "0"
                                    and text.lstrip("+-")[1:2] != "."):
            return text  # not a number, or a zero-padded code such as "05170052"
        kind = int if _INT.fullmatch(text) and not numeric_hint else float
    if kind is str:
        return text
    try:
        value = kind(float(text)) if kind is int else kind(text)
    except ValueError:
        return text
    return None if value == NO_VALUE else value


def _put(out: dict[str, Any], key: str, value: Any) -> None:
    """Set ``out[key]``; a repeated key turns into a list of values."""
    if key not in out:
        out[key] = value
    elif isinstance(out[key], list) and not isinstance(value, list):
        out[key].append(value)
    else:
        out[key] = [out[key], value]


def address_text(el: etree._Element) -> dict[str, Any]:
    """A core:Address (xAL) as flat CityJSON address fields (leaf element name → text)."""
    fields: dict[str, Any] = {}
    for c in el.iter():
        if isinstance(c.tag, str) and len(c) == 0 and (c.text or "").strip():
            _put(fields, _local(c.tag), c.text.strip())
    return fields


__all__ = ["AttributeReader", "address_text", "is_uro"]
