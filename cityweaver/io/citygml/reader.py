"""Streaming CityGML 1.0 / 2.0 building reader (PLATEAU uro ADE, AdV/NRW, Den Haag, ...).

The document is cut into ~1 MB runs of whole top-level members, each parsed by lxml
``fromstring`` (lxml ``iterparse`` over the whole document takes over wherever a run cannot be
cut or parsed exactly); each ``cityObjectMember`` is converted to a
:class:`~cityweaver.io.features.Feature` (Building + BuildingParts + BuildingInstallations)
and its run is freed, so memory does not grow with the file. Entities are never resolved and
nothing is fetched: a DOCTYPE is refused outright (XXE and entity-expansion bombs), because
CityGML never needs one.
"""

from __future__ import annotations

import operator
import re
from collections import Counter
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from lxml import etree

from cityweaver.io.citygml.attributes import ELEMENTS, AttributeReader, address_text, is_uro
from cityweaver.io.citygml.geometry import (
    GML,
    GML_ID,
    ORIENTED_TAGS,
    T_POLYGON,
    T_SURFACE_MEMBER,
    XLINK_HREF,
    GeometryBuilder,
    ShellChecker,
    semantics,
)
from cityweaver.io.citygml.documents import GMLSource, expand_inputs
from cityweaver.io.features import Feature
from cityweaver.geo.crs import (
    Reprojector,
    SourceCRS,
    choose_target,
    crs_is_geographic,
    parse_epsg_option,
    parse_srs_name,
)
from cityweaver.errors import InputError

CITYGML_VERSIONS = ("1.0", "2.0")
CORE_NS = [f"http://www.opengis.net/citygml/{v}" for v in CITYGML_VERSIONS]
BLDG_NS = {f"http://www.opengis.net/citygml/building/{v}" for v in CITYGML_VERSIONS}
GEN_NS = {f"http://www.opengis.net/citygml/generics/{v}" for v in CITYGML_VERSIONS}
APP_NS = [f"http://www.opengis.net/citygml/appearance/{v}" for v in CITYGML_VERSIONS]
MEMBER_TAGS = [f"{{{ns}}}cityObjectMember" for ns in CORE_NS] + [f"{{{GML}}}featureMember"]
# appearance is not converted: its (often file-sized) members are dropped as they are read
DROPPED_TAGS = [f"{{{ns}}}{tag}" for ns in APP_NS
                for tag in ("appearanceMember", "surfaceDataMember")]
# Orientable/TexturedSurface events only flag the member they are in (rare; see _iter_source)
ITER_TAGS = MEMBER_TAGS + [f"{{{GML}}}Envelope"] + DROPPED_TAGS + list(ORIENTED_TAGS)
_ORIENTED = frozenset(ORIENTED_TAGS)
CJ_TYPES = {"Building": "Building", "BuildingPart": "BuildingPart",
            "BuildingInstallation": "BuildingInstallation"}
SEMANTIC_TYPES = {"RoofSurface", "WallSurface", "GroundSurface", "ClosureSurface",
                  "OuterCeilingSurface", "OuterFloorSurface", "FloorSurface",
                  "InteriorWallSurface", "CeilingSurface", "Window", "Door"}
GEOM_PROP = re.compile(r"^lod(\d)(Solid|MultiSurface|FootPrint|RoofEdge|Geometry|MultiCurve|"
                       r"TerrainIntersection|ImplicitRepresentation)$")
SKIPPED = {"interiorBuildingInstallation", "interiorRoom", "appearance",
           "generalizesTo", "boundedBy_envelope"}
_LOD_ORDER = {"highest", "all", "0", "1", "2", "3", "4"}


def new_stats() -> dict[str, Any]:
    """The counters of an import; the summary prints them."""
    keys = ("files", "bytes", "buildings", "parts", "installations", "other_objects",
            "geometries", "surfaces", "lod0", "lod1", "lod2", "lod3", "lod4", "attributes",
            "attributes_decoded", "unknown_elements", "skipped_elements", "warnings",
            "geometry_problems", "degenerate_rings", "unresolved_xlinks", "open_shells",
            "duplicate_points", "surfaces_outside_solid", "without_geometry")
    stats: dict[str, Any] = dict.fromkeys(keys, 0)
    stats["unknown_tags"] = Counter()
    stats["warning_messages"] = []
    return stats


@lru_cache(maxsize=256)
def _geom_prop(name: str) -> re.Match[str] | None:
    """``lod2Solid`` → match (LoD, kind); cached, the same few names repeat all file long."""
    return GEOM_PROP.match(name)


_SPLIT: dict[str, tuple[str, str]] = {}  # tag → (namespace, local name); few distinct tags


def _split(tag: str) -> tuple[str, str]:
    try:
        return _SPLIT[tag]
    except KeyError:
        ns, _, local = tag[1:].rpartition("}") if tag.startswith("{") else ("", "", tag)
        _SPLIT[tag] = (ns, local)
        return ns, local


def _local(tag: str) -> str:
    try:
        return _SPLIT[tag][1]
    except KeyError:
        return _split(tag)[1]


def _ns(tag: str) -> str:
    return _split(tag)[0]


def sniff(source: GMLSource) -> str:
    """Check the document's head before parsing; return the CityGML version ("1.0"/"2.0")."""
    with source.open() as fh:
        head = fh.read(1 << 16)
    if not head.strip(b" \t\r\n\xef\xbb\xbf\x00"):
        raise InputError("empty file", source.name)
    for marker in (b"<!DOCTYPE", b"<!ENTITY"):
        pos = head.find(marker)
        if pos >= 0:
            raise InputError("DOCTYPE / entity declarations are refused (external entities and "
                             "entity expansion are never resolved)", source.name,
                             head[:pos].count(b"\n") + 1)
    found = set(re.findall(rb'"http://www\.opengis\.net/citygml/(\d\.\d)"', head))
    if b"3.0" in found and not found & {b"1.0", b"2.0"}:
        raise InputError("CityGML 3.0 is not supported (namespace "
                         "http://www.opengis.net/citygml/3.0); this importer reads CityGML 1.0 "
                         "and 2.0 — convert with citygml-tools 'downgrade' first", source.name)
    if b"2.0" in found:
        return "2.0"
    if b"1.0" in found:
        return "1.0"
    raise InputError("not CityGML 1.0/2.0 (no http://www.opengis.net/citygml/ namespace)",
                     source.name)


class CityGMLStream:
    """FeatureStream over the buildings of CityGML inputs; see :func:`read_citygml`."""

    def __init__(self, inputs: list[str], lod: str = "highest", crs: str = "auto",
                 crs_override: str | None = None):
        if str(lod) not in _LOD_ORDER:
            raise InputError(f"--lod must be highest, all or 0-4, not {lod!r}")
        if crs.strip().lower() not in ("auto", "keep"):
            parse_epsg_option(crs)  # fail early on a bad --crs
        self.inputs = [str(i) for i in inputs]
        self.lod = str(lod)
        self.crs = crs
        self.override = parse_epsg_option(crs_override) if crs_override else None
        self.sources = expand_inputs(self.inputs)
        self.epsg: int | None = None
        self.metadata: dict[str, Any] = {}
        self.stats = new_stats()
        self.current_source: str | None = None  # file the last yielded feature came from
        self._projectors: dict[int, Reprojector] = {}
        self._versions: set[str] = set()
        self._center: tuple[float, float] | None = None  # of the first envelope, source CRS
        self._counter = [0]  # for ids of objects without gml:id, unique over the stream
        self._checker: ShellChecker | None = None

    # public ---------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Feature]:
        for source in self.sources:
            self.current_source = source.name
            yield from self._iter_source(source)
            self._finish_check()
            self.stats["lods"] = {str(i): self.stats[f"lod{i}"] for i in range(5)
                                  if self.stats[f"lod{i}"]}
        if self.stats["buildings"] == 0:
            self.warn(f"no buildings found in {', '.join(self.inputs)}")

    def warn(self, message: str) -> None:
        self.stats["warnings"] += 1
        if len(self.stats["warning_messages"]) < 50:
            self.stats["warning_messages"].append(message)

    # per file ---------------------------------------------------------------------------------
    def _iter_source(self, source: GMLSource) -> Iterator[Feature]:
        try:
            version = sniff(source)
        except InputError as e:
            if not source.found or "malformed" in str(e) or "refused" in str(e):
                raise
            # a file met while walking a folder that is not CityGML 1.0/2.0 (e.g. a 3.0
            # copy beside the 2.0 data): skipped, and said so, rather than ending the import
            self.warn(f"skipped {e}")
            return
        self._versions.add(version)
        self.stats["files"] += 1
        self.stats["bytes"] += source.size
        resolver = source.codelists()
        attrs = AttributeReader(resolver, self.stats)
        srs: SourceCRS | None = None
        if self.override is not None:
            srs = SourceCRS(f"EPSG:{self.override}", self.override, self.override)
        counter = self._counter
        done = yield from self._split_members(source, _Walk(srs), attrs, counter)
        if done is not None:
            yield from self._iterparse(source, _Walk(srs, skip=done), attrs, counter)

    def _iterparse(self, source: GMLSource, walk: _Walk, attrs: AttributeReader,
                   counter: list[int]) -> Iterator[Feature]:
        """The general reader: lxml ``iterparse`` over the whole document."""
        with source.open() as fh:
            context = etree.iterparse(
                fh, events=("end",), tag=ITER_TAGS, resolve_entities=False, no_network=True,
                load_dtd=False, huge_tree=True, remove_comments=True, remove_pis=True,
                remove_blank_text=True)  # no whitespace nodes: less to build, walk, free
            try:
                yield from self._events((el for _, el in context), source, walk, attrs,
                                        counter)
            except etree.XMLSyntaxError as e:
                raise InputError(f"malformed XML: {e.msg}", source.name, e.lineno) from None

    def _split_members(self, source: GMLSource, walk: _Walk, attrs: AttributeReader,
                       counter: list[int]) -> Generator[Feature, None, int | None]:
        """The fast reader: the document cut into ~1 MB runs of whole top-level elements,
        each parsed by ``fromstring`` (libxml2 costs about half of what ``iterparse``'s
        push parser and event machinery do), its elements walked as ``iterparse`` would.

        Cuts are made after a member's end tag; a cut that is not between two top-level
        elements (inside a nested member, a comment, CDATA) leaves a run that does not
        parse. Any parse error or InputError (whose line numbers only the whole-document
        parse gets right), a document that is not UTF-8 or not cut this way, returns how
        many members were converted, and :meth:`_iterparse` goes on from there; None: the
        document was read to its end.
        """
        with source.open() as fh:
            try:
                for root in _Batches(fh):
                    if root is None:
                        return walk.members
                    flat = _top_level(root)
                    if flat is None:
                        events = etree.iterwalk(root, events=("end",), tag=ITER_TAGS)
                        yield from self._events((el for _, el in events), source, walk,
                                                attrs, counter)
                    else:  # the run is freed whole: releasing each member costs ~15 %
                        yield from self._events(flat, source, walk, attrs, counter, False)
            except (etree.XMLSyntaxError, InputError):
                return walk.members
        return None

    def _events(self, elements: Iterable[etree._Element], source: GMLSource, walk: _Walk,
                attrs: AttributeReader, counter: list[int],
                release: bool = True) -> Iterator[Feature]:
        """Both readers' handling of the ``ITER_TAGS`` elements, at their end, in order;
        ``release``: free each member (and what came before it) once it is converted."""
        for el in elements:
            tag = el.tag
            if tag in _ORIENTED:  # kept in the tree: it is inside a member
                walk.oriented = True
                continue
            if _local(tag) == "Envelope":
                if walk.srs is None and el.get("srsName"):
                    walk.srs = self._parse_srs(el.get("srsName"), source, el.sourceline)
                if self._center is None:
                    self._center = _envelope_center(el)
                continue
            if tag in MEMBER_TAGS:
                if walk.srs is None:
                    walk.srs = self._srs_in(el, source)
                if walk.members >= walk.skip:
                    yield from self._member(el, source, walk.srs, attrs, counter,
                                            walk.oriented)
                walk.members += 1  # after the member: one that raised is converted again
                walk.oriented = False
            if release:
                _release(el)

    def _parse_srs(self, name: str, source: GMLSource, line: int | None) -> SourceCRS:
        try:
            return parse_srs_name(name, source.name)
        except InputError as e:
            raise InputError(str(e).split(": ", 1)[-1], source.name, line) from None

    def _srs_in(self, member: etree._Element, source: GMLSource) -> SourceCRS | None:
        for el in member.iter():
            name = el.get("srsName") if isinstance(el.tag, str) else None
            if name:
                return self._parse_srs(name, source, el.sourceline)
        return None

    # per member ----------------------------------------------------------------------------------
    def _member(self, member: etree._Element, source: GMLSource, srs: SourceCRS | None,
                attrs: AttributeReader, counter: list[int],
                oriented: bool) -> Iterator[Feature]:
        for child in member:
            if not isinstance(child.tag, str):
                continue
            if _local(child.tag) != "Building" or _ns(child.tag) not in BLDG_NS:
                self.stats["other_objects"] += 1
                continue
            if srs is None:
                raise InputError("no srsName on the envelope or the geometry; give the CRS "
                                 "with --crs-override EPSG:N", source.name, child.sourceline)
            geom = GeometryBuilder(child, source.name, self.stats, oriented)
            conv = _Converter(geom, attrs, self.lod, self.stats, source.name, counter)
            root_id = conv.convert(child, "Building", None)
            objects = conv.objects
            verts = geom.vertices()
            verts = self._project(verts, srs, objects[root_id], source)
            self._check(conv, verts)
            yield Feature(root_id, objects, verts)

    def _project(self, verts: np.ndarray, srs: SourceCRS, root: dict[str, Any],
                 source: GMLSource) -> np.ndarray:
        if self.epsg is None:
            where = self._center
            if where is None and len(verts):
                where = (float(np.median(verts[:, 0])), float(np.median(verts[:, 1])))
            self.epsg = choose_target(srs, self.crs, where, _prefecture(root, source.name))
            self.metadata = self._header_metadata(srs)
        proj = self._projectors.get(srs.epsg)
        if proj is None:
            proj = self._projectors[srs.epsg] = Reprojector(srs, self.epsg)
        out = proj(verts)
        # one finiteness check per building on the result: a nan/inf input stays non-finite
        # through the transform, and only then is the input looked at for the message
        if not np.isfinite(out).all():
            if not np.isfinite(verts).all():
                raise InputError("coordinates are not finite numbers", source.name)
            raise InputError(f"coordinates cannot be transformed from EPSG:{srs.epsg} to "
                             f"EPSG:{self.epsg} (wrong srsName or axis order?); see "
                             f"--crs-override", source.name)
        return out

    def _header_metadata(self, srs: SourceCRS) -> dict[str, Any]:
        src: dict[str, Any] = {"inputs": self.inputs, "srsName": srs.srs_name,
                               "sourceCRS": f"EPSG:{srs.epsg}",
                               "citygmlVersion": sorted(self._versions)}
        if srs.vertical:
            src["heightCRS"] = f"EPSG:{srs.vertical}"
        return {"cw_import": src}

    def _check(self, conv: _Converter, verts: np.ndarray) -> None:
        """Queue the building for the open-shell / duplicate-point count (nothing repaired)."""
        if self._checker is None:
            tol = 1e-9 if self.epsg is not None and crs_is_geographic(self.epsg) else 1e-3
            self._checker = ShellChecker(tol)
        self._checker.add(verts, conv.geom.ring_starts, conv.ranges)

    def _finish_check(self) -> None:
        if self._checker is None:
            return
        self._checker.flush()
        new_shells = self._checker.open_shells - self.stats["open_shells"]
        new_dups = self._checker.duplicates - self.stats["duplicate_points"]
        self.stats["open_shells"] += new_shells
        self.stats["duplicate_points"] += new_dups
        self.stats["geometry_problems"] += new_shells + new_dups


# What _Converter._property does with a property element (plain ints: an Enum member
# lookup costs more than the dispatch it would name)
(P_URO, P_GEN, P_GEOM, P_BOUNDED, P_ATTR, P_CHILDREN, P_TEXT, P_ADDRESS, P_SKIPPED, P_UNKNOWN,
 P_IGNORED) = range(11)
# P_GEOM arg: (LoD, geometry kind); P_ATTR: a bldg/core thematic attribute (or unknown, says
# AttributeReader); P_CHILDREN arg: the child object's local name; P_TEXT: gml:name /
# gml:description (arg: the attribute name); P_IGNORED: gml:boundedBy (the envelope)


_PROP_KIND: dict[str, tuple[int, Any]] = {}  # property tag → (P_*, arg); few distinct tags


def _prop_kind(tag: str) -> tuple[int, Any]:
    """Classify a property tag once, so the per-element dispatch is one dict lookup."""
    ns, name = _split(tag)
    kind: tuple[int, Any] = (P_UNKNOWN, None)
    if ns in BLDG_NS:
        m = _geom_prop(name)
        if m:
            skip = m.group(2) in ("MultiCurve", "TerrainIntersection", "ImplicitRepresentation")
            kind = (P_SKIPPED, None) if skip else (P_GEOM, (int(m.group(1)), m.group(2)))
        elif name == "boundedBy":
            kind = (P_BOUNDED, None)
        elif name == "consistsOfBuildingPart":
            kind = (P_CHILDREN, "BuildingPart")
        elif name == "outerBuildingInstallation":
            kind = (P_CHILDREN, "BuildingInstallation")
        elif name == "address":
            kind = (P_ADDRESS, None)
        else:
            kind = (P_SKIPPED, None) if name in SKIPPED else (P_ATTR, None)
    elif ns == GML:
        if name in ("name", "description"):
            kind = (P_TEXT, name)
        elif name == "boundedBy":
            kind = (P_IGNORED, None)
    elif ns in GEN_NS:
        kind = (P_GEN, None)
    elif is_uro(ns):
        kind = (P_URO, None)
    elif ns in CORE_NS:
        kind = (P_SKIPPED, None) if name in SKIPPED else (P_ATTR, None)
    elif "/appearance/" in ns:
        kind = (P_SKIPPED, None)
    _PROP_KIND[tag] = kind
    return kind


_SURFACE_PROP: dict[str, int | str | None] = {}  # see _surface_prop


def _surface_prop(tag: str) -> int | str | None:
    """A boundary surface's property tag → the LoD of a ``lodNMultiSurface``, ``"opening"``,
    or None; by local name (any namespace), cached per tag."""
    name = _local(tag)
    m = _geom_prop(name)
    kind = int(m.group(1)) if m and m.group(2) == "MultiSurface" else \
        "opening" if name == "opening" else None
    _SURFACE_PROP[tag] = kind
    return kind


@dataclass
class _Walk:
    """Where one document's reading stands (see ``CityGMLStream._events``)."""

    srs: SourceCRS | None
    skip: int = 0  # members converted by the fast reader before it gave up: only released
    members: int = 0  # member elements met so far
    oriented: bool = False  # an Orientable/TexturedSurface ended since the last member


_MEMBER_START = re.compile(rb"<((?:[A-Za-z_][\w.-]*:)?)(cityObjectMember|featureMember)[\s>]")
_ROOT_START = re.compile(rb"<([A-Za-z_][\w.:-]*)")
_XML_SPACE = b" \t\r\n"


class _Batches:
    """A CityGML byte stream as parsed runs of whole top-level elements: each yielded root
    holds the run (the first one the document's head too); None where no exact cut can be
    made (see ``CityGMLStream._split_members``). Blocks are read as needed: flat memory."""

    BLOCK = 1 << 20  # bytes read at a time, and the least bytes in a run
    LIMIT = 64 << 20  # a longer run without a member end tag: left to iterparse

    def __init__(self, fh: Any):
        self.fh = fh
        self.buf = b""
        self.pos = 0
        # the options of _iterparse; one parser per document (lxml parsers are not shared
        # between threads)
        self.parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False,
                                      huge_tree=True, remove_comments=True, remove_pis=True,
                                      remove_blank_text=True)

    def _more(self) -> bool:
        data = self.fh.read(self.BLOCK)
        if not data:
            return False
        self.buf = self.buf[self.pos:] + data
        self.pos = 0
        return True

    def __iter__(self) -> Iterator[etree._Element | None]:
        while len(self.buf) < 2 * self.BLOCK and self._more():
            pass
        m = _MEMBER_START.search(self.buf)
        root = _ROOT_START.search(self.buf, 0, m.start()) if m else None
        if m is None or root is None:
            yield None
            return
        end = b"</" + m.group(1) + m.group(2) + b">"
        close = b"</" + root.group(1) + b">"
        run = self._cut(end, close)
        if run is None:
            yield None
            return
        doc = etree.fromstring(run + close, self.parser)
        local = etree.QName(doc).localname
        qname = f"{doc.prefix}:{local}" if doc.prefix else local
        if (doc.getroottree().docinfo.encoding or "").lower() != "utf-8" or \
                f"</{qname}>".encode() != close:
            yield None
            return
        yield doc
        prefix = (f"<{qname}" + "".join(f' xmlns{":" + p if p else ""}="{_escape(uri)}"'
                                        for p, uri in doc.nsmap.items()) + ">").encode()
        del doc
        while self.pos < len(self.buf) or self._more():
            run = self._cut(end, close)
            if run is None:
                yield None
                return
            yield etree.fromstring(prefix + run + close, self.parser)

    def _cut(self, end: bytes, close: bytes) -> bytes | None:
        """The next run: up to a member end tag at least BLOCK bytes on, or the rest of the
        document without the root's end tag; None when neither is there."""
        stop = self.buf.find(end, self.pos + self.BLOCK)
        while stop < 0:
            if len(self.buf) - self.pos > self.LIMIT:
                return None
            if not self._more():
                rest = self.buf[self.pos:].rstrip(_XML_SPACE)
                self.pos = len(self.buf)
                return rest[:-len(close)] if rest.endswith(close) else None
            stop = self.buf.find(end, self.pos + self.BLOCK)
        stop += len(end)
        run = self.buf[self.pos:stop]
        self.pos = stop
        return run


def _escape(value: str) -> str:
    """An attribute value's text for double quotes (xml.sax.saxutils would import urllib)."""
    return value.replace("&", "&amp;").replace("<", "&lt;").replace('"', "&quot;")


def _top_level(root: etree._Element) -> list[etree._Element] | None:
    """The ``ITER_TAGS`` elements of a parsed run when they are just the root's children
    (members, appearance members), found by one C-level ``iter``: then document order is
    ``iterparse``'s order. None when anything is nested (the head's envelope, an Orientable
    surface, a member in a member): ``iterwalk``'s end events give that order.
    """
    tagged = list(root.iter(ITER_TAGS))
    if len(tagged) == len(root) and all(map(operator.is_, tagged, root)):
        return tagged
    return None


def _release(el: etree._Element) -> None:
    """Free a processed element and its already-processed siblings (flat memory)."""
    el.clear(keep_tail=False)
    parent = el.getparent()
    if parent is not None:
        while el.getprevious() is not None:
            del parent[0]


def _envelope_center(env: etree._Element) -> tuple[float, float] | None:
    """Centre (first two coordinates) of a gml:Envelope; None when it is unreadable."""
    try:
        lo = [float(v) for v in (env.findtext("{*}lowerCorner") or "").split()]
        hi = [float(v) for v in (env.findtext("{*}upperCorner") or "").split()]
    except ValueError:
        return None
    if len(lo) < 2 or len(hi) < 2:
        return None
    return (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2


def _prefecture(root: dict[str, Any], name: str) -> int | None:
    """The PLATEAU prefecture code of a building (uro ID attributes, else the path)."""
    attrs = root.get("attributes", {})
    bid = attrs.get("uro:buildingIDAttribute")
    if isinstance(bid, list):
        bid = bid[0] if bid else None
    if isinstance(bid, dict):
        for key in ("uro:prefecture_code", "uro:prefecture", "uro:city_code", "uro:city",
                    "uro:buildingID"):
            val = str(bid.get(key, ""))
            if val[:2].isdigit():
                return int(val[:2])
    m = re.search(r"(?:^|[/\\!])(\d{2})\d{3}_[a-z]", name)
    return int(m.group(1)) if m else None


class _Converter:
    """Building / BuildingPart / BuildingInstallation element → CityJSON CityObjects."""

    def __init__(self, geom: GeometryBuilder, attrs: AttributeReader, lod: str,
                 stats: dict[str, Any], path: str, counter: list[int]):
        self.geom = geom
        self.attrs = attrs
        self.lod = lod
        self.stats = stats
        self.path = path
        self.counter = counter
        self.objects: dict[str, dict[str, Any]] = {}
        self.ranges: list[tuple[str, int, int]] = []  # (type, first, end vertex) per geometry

    def _id(self, el: etree._Element) -> str:
        gid = el.get(GML_ID)
        if gid and gid not in self.objects:
            return gid
        self.counter[0] += 1
        return f"{gid or 'object'}-{self.counter[0]}"

    def convert(self, el: etree._Element, cj_type: str, parent: str | None) -> str:
        """Convert ``el`` and its parts/installations into ``self.objects``; return its id."""
        oid = self._id(el)
        obj: dict[str, Any] = {"type": cj_type}
        self.objects[oid] = obj
        if parent is not None:
            obj["parents"] = [parent]
        self.stats[{"Building": "buildings", "BuildingPart": "parts",
                    "BuildingInstallation": "installations"}[cj_type]] += 1
        attributes: dict[str, Any] = {}
        geoms: dict[int, list[tuple[str, etree._Element]]] = {}
        bounded: list[etree._Element] = []
        children: list[tuple[etree._Element, str]] = []
        for child in el:
            if isinstance(child.tag, str):
                self._property(child, obj, attributes, geoms, bounded, children)
        self.stats["attributes"] += len(attributes)
        if attributes:
            obj["attributes"] = attributes
        obj["geometry"] = self._geometry(geoms, bounded)
        if not obj["geometry"]:
            self.stats["without_geometry"] += 1
        kids = [self.convert(child_el, child_type, oid) for child_el, child_type in children]
        if kids:
            obj["children"] = kids
        return oid

    def _property(self, child: etree._Element, obj: dict[str, Any], attributes: dict[str, Any],
                  geoms: dict[int, list[tuple[str, etree._Element]]],
                  bounded: list[etree._Element],
                  children: list[tuple[etree._Element, str]]) -> None:
        tag = child.tag
        what, arg = _PROP_KIND.get(tag) or _prop_kind(tag)
        if what == P_URO:
            self.attrs.uro(child, attributes)
        elif what == P_GEN:
            self.attrs.generic(child, attributes)
        elif what == P_GEOM:
            geoms.setdefault(arg[0], []).append((arg[1], child))
        elif what == P_BOUNDED:
            bounded.extend(child.iterchildren(ELEMENTS))
        elif what == P_ATTR:
            if not self.attrs.bldg(child, attributes):
                self._unknown(child)
        elif what == P_CHILDREN:  # BuildingPart / BuildingInstallation (arg: local name)
            children += [(c, arg) for c in child
                         if isinstance(c.tag, str) and _local(c.tag) == arg]
        elif what == P_TEXT:
            text = (child.text or "").strip()
            if text:
                attributes[arg] = text if arg not in attributes else \
                    f"{attributes[arg]}; {text}"
        elif what == P_ADDRESS:
            for a in child:
                if isinstance(a.tag, str):
                    obj.setdefault("address", []).append(address_text(a))
        elif what == P_SKIPPED:
            self.stats["skipped_elements"] += 1
        elif what == P_UNKNOWN:
            self._unknown(child)

    def _unknown(self, el: etree._Element) -> None:
        self.stats["unknown_elements"] += 1
        prefix = el.prefix or _ns(el.tag)
        self.stats["unknown_tags"][f"{prefix}:{_local(el.tag)}"] += 1

    # geometry ----------------------------------------------------------------------------------
    def _semantic_index(self, bounded: list[etree._Element]) -> dict[int, list]:
        """Map boundary polygons to their semantic type; group boundary surfaces by LoD."""
        by_lod: dict[int, list] = {}
        known = self.geom.boundary_polygons
        for surface in bounded:
            stype = _local(surface.tag)
            if stype not in SEMANTIC_TYPES:
                self._unknown(surface)
                continue
            for prop in surface.iterchildren(ELEMENTS):
                tag = prop.tag
                lod = _SURFACE_PROP.get(tag, False)
                if lod is False:
                    lod = _surface_prop(tag)
                if isinstance(lod, int):
                    # a C-level iter, not an XPath call per surface (~3x cheaper here); the
                    # ids (None for a polygon without one) are kept for _outside_solid
                    polygons = list(prop.iter(T_POLYGON))
                    gids = [p.get(GML_ID) for p in polygons]
                    by_lod.setdefault(lod, []).append((stype, prop, gids))
                    # in C; an id-less polygon's None / "" key is never looked up
                    self.geom.semantic_of.update(dict.fromkeys(gids, stype))
                    known.update(zip(gids, polygons))  # what xlinks resolve to (see geometry)
                elif lod == "opening":
                    for opening in prop:
                        if isinstance(opening.tag, str):
                            self._semantic_index([opening])
        known.pop(None, None)  # like the full index: no id, no target
        known.pop("", None)
        return by_lod

    def _wanted(self, lods: set[int]) -> list[int]:
        if not lods:
            return []
        if self.lod == "highest":
            return [max(lods)]
        if self.lod == "all":
            return sorted(lods)
        return [int(self.lod)] if int(self.lod) in lods else []

    def _geometry(self, geoms: dict[int, list[tuple[str, etree._Element]]],
                  bounded: list[etree._Element]) -> list[dict[str, Any]]:
        by_lod = self._semantic_index(bounded)
        out: list[dict[str, Any]] = []
        for lod in self._wanted(set(geoms) | set(by_lod)):
            props = geoms.get(lod, [])
            solids = [p for k, p in props if k == "Solid"]
            for prop in solids:
                g = self._track(self._solid, prop, lod)
                if g is not None:
                    out.append(g)
            for kind, prop in props:
                if kind != "Solid":
                    g = self._track(self._multi_prop, prop, lod)
                    if g is not None:
                        out.append(g)
            if lod in by_lod and not solids:
                g = self._track(self._multi_bounded, by_lod[lod], lod)
                if g is not None:
                    out.append(g)
            elif lod in by_lod:
                self._outside_solid(by_lod[lod], solids)
        for g in out:
            self.stats[f"lod{g['lod']}"] += 1
            self.stats["geometries"] += 1
        return out

    def _track(self, make: Any, *args: Any) -> dict[str, Any] | None:
        """Build one geometry and remember the vertex range its rings were stored in."""
        v0 = self.geom.count
        g = make(*args)
        if g is not None:
            self.ranges.append((g["type"], v0, self.geom.count))
        return g

    def _multi_prop(self, prop: etree._Element, lod: int) -> dict[str, Any] | None:
        surfaces, sem = self.geom.multi_surface(prop)
        return self._multi(surfaces, sem, lod) if surfaces else None

    def _multi_bounded(self, bounded: list, lod: int) -> dict[str, Any] | None:
        """One MultiSurface of a LoD's boundedBy surfaces, each typed by its surface."""
        surfaces: list = []
        sem: list = []
        for stype, prop, _ in bounded:
            s, _ = self.geom.multi_surface(prop)
            surfaces += s
            sem += [stype] * len(s)
        return self._multi(surfaces, sem, lod) if surfaces else None

    def _multi(self, surfaces: list, sem: list, lod: int) -> dict[str, Any]:
        g: dict[str, Any] = {"type": "MultiSurface", "lod": str(lod), "boundaries": surfaces}
        s = semantics(sem)
        if s:
            g["semantics"] = s
        self.stats["surfaces"] += len(surfaces)
        return g

    def _solid(self, prop: etree._Element, lod: int) -> dict[str, Any] | None:
        body = next((c for c in prop if isinstance(c.tag, str)), None)
        if body is None:
            return None
        name = _local(body.tag)
        if name == "Solid":
            shells, sems = self.geom.solid(body)
            if not shells:
                return None
            g: dict[str, Any] = {"type": "Solid", "lod": str(lod), "boundaries": shells}
            self.stats["surfaces"] += sum(len(s) for s in shells)
        elif name in ("CompositeSolid", "MultiSolid"):
            solids, sems = [], []
            for member in body.iter(f"{{{GML}}}Solid"):
                sh, se = self.geom.solid(member)
                if sh:
                    solids.append(sh)
                    sems.append(se)
            if not solids:
                return None
            g = {"type": name, "lod": str(lod), "boundaries": solids}
            self.stats["surfaces"] += sum(len(s) for sol in solids for s in sol)
        else:
            self._unknown(body)
            return None
        s = semantics(sems)
        if s:
            g["semantics"] = s
        return g

    def _outside_solid(self, surfaces: list, solids: list[etree._Element]) -> None:
        """Count boundary polygons that no solid of the same LoD refers to (not written)."""
        used: set[str | None] = set()
        for s in solids:  # inline polygon ids and xlink targets, one single-tag walk each
            used.update([e.get(GML_ID) for e in s.iter(T_POLYGON)])
            used.update([h.lstrip("#") for e in s.iter(T_SURFACE_MEMBER)
                         if (h := e.get(XLINK_HREF))])
        contains = used.__contains__  # the polygon ids were listed by _semantic_index
        outside = sum(len(gids) - sum(map(contains, gids)) for _, _, gids in surfaces)
        self.stats["surfaces_outside_solid"] += outside


def read_citygml(inputs: list[str], lod: str = "highest", crs: str = "auto",
                 crs_override: str | None = None) -> CityGMLStream:
    """A FeatureStream over every building in CityGML 1.0/2.0 files, folders or zips.

    ``lod``: ``highest`` (per object), ``all`` or one LoD. ``crs``: ``auto`` (geographic input
    → JGD2011 plane-rectangular zone / UTM; projected kept), ``keep`` or ``EPSG:N``.
    ``crs_override``: ``EPSG:N`` to use instead of (or where there is no) srsName.
    """
    return CityGMLStream(list(inputs), lod=lod, crs=crs, crs_override=crs_override)
