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

import re
import zipfile
import zlib
from collections import Counter
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from lxml import etree

from cityweaver import log
from cityweaver.errors import InputError
from cityweaver.geo.crs import (
    Reprojector,
    SourceCRS,
    choose_target,
    is_geographic,
    parse_epsg_option,
    parse_srs_name,
)
from cityweaver.io.citygml.attributes import AttributeReader
from cityweaver.io.citygml.documents import GMLSource, documents
from cityweaver.io.citygml.geometry import GML, ORIENTED_TAGS, GeometryBuilder
from cityweaver.io.citygml.objects import ObjectConverter
from cityweaver.io.citygml.runs import Runs, free_element, top_level_members
from cityweaver.io.citygml.shells import ShellChecker
from cityweaver.io.citygml.tags import APP_NS, BLDG_NS, CORE_NS, local_name, namespace
from cityweaver.io.features import Feature
from cityweaver.io.names import shareable_name

MEMBER_TAGS = [f"{{{ns}}}cityObjectMember" for ns in CORE_NS] + [f"{{{GML}}}featureMember"]
# appearance is not converted: its (often file-sized) members are dropped as they are read
DROPPED_TAGS = [f"{{{ns}}}{tag}" for ns in APP_NS
                for tag in ("appearanceMember", "surfaceDataMember")]
# Orientable/TexturedSurface events only flag the member they are in (rare; see _iter_source)
ITER_TAGS = MEMBER_TAGS + [f"{{{GML}}}Envelope"] + DROPPED_TAGS + list(ORIENTED_TAGS)
_ORIENTED = frozenset(ORIENTED_TAGS)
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


def sniff(source: GMLSource) -> str:
    """Check the document's head before parsing; return the CityGML version ("1.0"/"2.0").

    The head is the whole prolog (everything before the root element, however long: a
    DOCTYPE behind a 70 kB comment is still refused) and 64 KiB beyond it."""
    with source.open() as fh:
        head = _prolog_and_more(fh)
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


_NON_FINITE = re.compile(rb"<(?:gml:)?(?:posList|pos|coordinates)\b[^>]*>[^<]*?"
                         rb"(?<![\w.])[+-]?(?:nan|inf)", re.IGNORECASE)


def _non_finite_line(source: GMLSource, gml_id: Any) -> int | None:
    """The line of the first coordinate list holding NaN or infinity, from the building's
    ``gml:id`` on (None where it cannot be found). Only an error pays for this second read:
    the reader's hot path checks a whole building's projected vertices at once."""
    try:
        with source.open() as fh:
            data = fh.read()
    except (OSError, zipfile.BadZipFile, zlib.error, EOFError):
        return None
    start = data.find(f'gml:id="{gml_id}"'.encode()) if isinstance(gml_id, str) else -1
    m = _NON_FINITE.search(data, max(start, 0))
    if m is None and start > 0:
        m = _NON_FINITE.search(data)
    return None if m is None else data.count(b"\n", 0, m.end()) + 1


def _xml_message(e: etree.XMLSyntaxError) -> str:
    """libxml2's complaint in our words. Its size limits stay on (no ``huge_tree``): a zip
    member that inflates to gigabytes of one text node stops at 10 MB instead of filling
    memory, and no real coordinate list or attribute comes near that."""
    if "too long" in (e.msg or "") or "Resource limit" in (e.msg or ""):
        return ("malformed XML: a text node or attribute longer than libxml2's 10 MB limit "
                "(no CityGML coordinate list is that long)")
    return f"malformed XML: {e.msg}"


MAX_PROLOG = 64 << 20  # bytes of comments and PIs before the root element that we read through


def _prolog_and_more(fh: Any, more: int = 1 << 16) -> bytes:
    """The bytes up to the root element's start tag (comments, PIs, a DOCTYPE), plus
    ``more``; stops at MAX_PROLOG (the rest is then the parser's to refuse)."""
    buf = fh.read(more)
    pos = 0
    while len(buf) < MAX_PROLOG:
        pos = _prolog_end(buf, pos)
        if pos >= 0:
            return buf + fh.read(more)
        pos = -pos - 1  # resume from the last complete construct
        chunk = fh.read(1 << 20)
        if not chunk:
            return buf
        buf += chunk
    return buf


def _prolog_end(buf: bytes, pos: int) -> int:
    """Where the root element starts in ``buf`` (scanning from ``pos``), or -(p + 1) where
    the buffer ends inside the prolog at construct start p."""
    while True:
        while pos < len(buf) and buf[pos] in b" \t\r\n\xef\xbb\xbf\x00":
            pos += 1
        if pos >= len(buf) - 9:
            return -(pos + 1)
        for start, end in ((b"<?", b"?>"), (b"<!--", b"-->")):
            if buf.startswith(start, pos):
                stop = buf.find(end, pos + len(start))
                if stop < 0:
                    return -(pos + 1)
                pos = stop + len(end)
                break
        else:
            return pos  # a DOCTYPE (found by the marker check) or the root element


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
        self.sources = documents(self.inputs)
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
            try:
                yield from self._iter_source(source)
            except (zipfile.BadZipFile, zlib.error, EOFError) as e:  # a damaged archive member
                raise InputError(f"damaged zip member ({e})", source.name) from None
            self._finish_check()
            self.stats["lods"] = {str(i): self.stats[f"lod{i}"] for i in range(5)
                                  if self.stats[f"lod{i}"]}
        if self.stats["buildings"] == 0:
            self.warn(f"no buildings found in {', '.join(self.inputs)}")

    def warn(self, message: str) -> None:
        """A warning on stderr (:func:`cityweaver.log.warn`), counted (and the first 50 kept)
        in the stats."""
        log.warn(message)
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
                load_dtd=False, huge_tree=False, remove_comments=True, remove_pis=True,
                remove_blank_text=True)  # no whitespace nodes: less to build, walk, free
            try:
                yield from self._events((el for _, el in context), source, walk, attrs,
                                        counter)
            except etree.XMLSyntaxError as e:
                raise InputError(_xml_message(e), source.name, e.lineno) from None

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
                for root in Runs(fh):
                    if root is None:
                        return walk.members
                    flat = top_level_members(root, ITER_TAGS)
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
            if local_name(tag) == "Envelope":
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
                free_element(el)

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
            if local_name(child.tag) != "Building" or namespace(child.tag) not in BLDG_NS:
                self.stats["other_objects"] += 1
                continue
            if srs is None:
                raise InputError("no srsName on the envelope or the geometry; give the CRS "
                                 "with --crs-override EPSG:N", source.name, child.sourceline)
            geom = GeometryBuilder(child, source.name, self.stats, oriented)
            conv = ObjectConverter(geom, attrs, self.lod, self.stats, source.name, counter)
            root_id = conv.convert(child, "Building", None)
            objects = conv.objects
            verts = geom.vertices()
            verts = self._project(verts, srs, objects[root_id], source, root_id)
            self._check(conv, verts)
            yield Feature(root_id, objects, verts)

    def _project(self, verts: np.ndarray, srs: SourceCRS, root: dict[str, Any],
                 source: GMLSource, root_id: str) -> np.ndarray:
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
                raise InputError("coordinates are not finite numbers (NaN or infinity)",
                                 source.name, _non_finite_line(source, root_id))
            raise InputError(f"coordinates cannot be transformed from EPSG:{srs.epsg} to "
                             f"EPSG:{self.epsg} (wrong srsName or axis order?); see "
                             f"--crs-override", source.name)
        return out

    def _header_metadata(self, srs: SourceCRS) -> dict[str, Any]:
        src: dict[str, Any] = {"inputs": [shareable_name(i) for i in self.inputs],
                               "srsName": srs.srs_name,
                               "sourceCRS": f"EPSG:{srs.epsg}",
                               "citygmlVersion": sorted(self._versions)}
        if srs.vertical:
            src["heightCRS"] = f"EPSG:{srs.vertical}"
        return {"cw_import": src}

    def _check(self, conv: ObjectConverter, verts: np.ndarray) -> None:
        """Queue the building for the open-shell / duplicate-point count (nothing repaired)."""
        if self._checker is None:
            tol = 1e-9 if is_geographic(self.epsg) else 1e-3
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


@dataclass
class _Walk:
    """Where one document's reading stands (see ``CityGMLStream._events``)."""

    srs: SourceCRS | None
    skip: int = 0  # members converted by the fast reader before it gave up: only released
    members: int = 0  # member elements met so far
    oriented: bool = False  # an Orientable/TexturedSurface ended since the last member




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



def read_citygml(inputs: list[str], lod: str = "highest", crs: str = "auto",
                 crs_override: str | None = None) -> CityGMLStream:
    """A FeatureStream over every building in CityGML 1.0/2.0 files, folders or zips.

    ``lod``: ``highest`` (per object), ``all`` or one LoD. ``crs``: ``auto`` (geographic input
    → JGD2011 plane-rectangular zone / UTM; projected kept), ``keep`` or ``EPSG:N``.
    ``crs_override``: ``EPSG:N`` to use instead of (or where there is no) srsName.
    """
    return CityGMLStream(list(inputs), lod=lod, crs=crs, crs_override=crs_override)
