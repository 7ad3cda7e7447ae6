"""GML 3.1 geometry of one CityGML building → CityJSON boundaries with real coordinates.

A :class:`GeometryBuilder` lives for one ``cityObjectMember``: it collects ring coordinates as
numpy arrays (one ``float`` parse per ``posList``, no Python loop over numbers) and hands out
vertex indices; the caller concatenates and reprojects all of a building's vertices at once.
``xlink:href`` surface members are resolved through an index of the member's ``gml:id``-bearing
surfaces, built once per member, so a ``lod2Solid`` that points at its ``boundedBy`` polygons
gets their coordinates and their semantics.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import orjson
from lxml import etree

from cityweaver.errors import InputError

fromstring = np.fromstring
float64 = np.float64

GML = "http://www.opengis.net/gml"
XLINK_HREF = "{http://www.w3.org/1999/xlink}href"
GML_ID = f"{{{GML}}}id"

T_POLYGON = f"{{{GML}}}Polygon"
T_SURFACE_MEMBER = f"{{{GML}}}surfaceMember"
T_SURFACE_MEMBERS = f"{{{GML}}}surfaceMembers"
T_COMPOSITE_SURFACE = f"{{{GML}}}CompositeSurface"
T_MULTI_SURFACE = f"{{{GML}}}MultiSurface"
T_ORIENTABLE = f"{{{GML}}}OrientableSurface"
T_BASE_SURFACE = f"{{{GML}}}baseSurface"
T_SURFACE = f"{{{GML}}}Surface"
T_PATCHES = f"{{{GML}}}patches"
T_TRIANGLE = f"{{{GML}}}Triangle"
T_TRIANGULATED = f"{{{GML}}}TriangulatedSurface"
T_SOLID = f"{{{GML}}}Solid"
T_COMPOSITE_SOLID = f"{{{GML}}}CompositeSolid"
T_MULTI_SOLID = f"{{{GML}}}MultiSolid"
T_SOLID_MEMBER = f"{{{GML}}}solidMember"
T_EXTERIOR = f"{{{GML}}}exterior"
T_INTERIOR = f"{{{GML}}}interior"
T_OUTER = f"{{{GML}}}outerBoundaryIs"
T_INNER = f"{{{GML}}}innerBoundaryIs"
T_LINEAR_RING = f"{{{GML}}}LinearRing"
T_POSLIST = f"{{{GML}}}posList"
T_POS = f"{{{GML}}}pos"
T_COORDINATES = f"{{{GML}}}coordinates"
T_TEXTURED = "TexturedSurface"  # CityGML 1.0/2.0 tex:TexturedSurface (local name)

# Elements an xlink may point at when it stands for a surface.
T_TEXTURED_TAGS = tuple(f"{{http://www.opengis.net/citygml/texturedsurface/{v}}}TexturedSurface"
                        for v in ("1.0", "2.0"))
ORIENTED_TAGS = (T_ORIENTABLE, *T_TEXTURED_TAGS)  # surfaces whose orientation may flip
SURFACE_TAGS = (T_POLYGON, T_COMPOSITE_SURFACE, T_ORIENTABLE, T_MULTI_SURFACE, T_SURFACE,
                T_TRIANGULATED, *T_TEXTURED_TAGS)

Rings = list[list[int]]  # one surface: exterior ring then interiors (vertex indices)


def _floats(text: str | None, el: etree._Element, path: str | None) -> np.ndarray:
    """Whitespace-separated numbers → float64, parsed in C (``np.fromstring`` text mode).

    At a bad token recent NumPy raises ValueError, older NumPy (we allow >= 1.26) stops with
    a DeprecationWarning, made an error here; either way a one-line error naming the
    element's line. The warnings context costs about as much as parsing a ring, so the hot
    path (:func:`_parse_all`) checks its result instead and only comes here when that check
    fails or cannot be made.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            return fromstring(text or "", dtype=float64, sep=" ")
        except (ValueError, DeprecationWarning):
            raise InputError(f"bad number in <{etree.QName(el).localname}>", path,
                             el.sourceline) from None


def ring_coordinates(ring: etree._Element, path: str | None = None) -> np.ndarray:
    """(k, 3) float64 of a LinearRing from posList, pos children or the GML 2 coordinates."""
    pl = ring.find(T_POSLIST)
    if pl is not None:
        vals = _floats(pl.text, pl, path)
        dim = int(pl.get("srsDimension") or ring.get("srsDimension") or 3)
    else:
        coords = ring.find(T_COORDINATES)
        if coords is not None:
            cs = coords.get("cs", ",")
            vals = _floats((coords.text or "").replace(cs, " "), coords, path)
            dim = 3 if len((coords.text or "").split()[0].split(cs)) >= 3 else 2
        else:
            pos = ring.findall(T_POS)
            vals = _floats(" ".join(p.text or "" for p in pos), ring, path)
            dim = len((pos[0].text or "").split()) if pos else 3
    if dim not in (2, 3) or len(vals) % dim:
        raise InputError(f"ring with {len(vals)} numbers is not a list of {dim}D points", path,
                         ring.sourceline)
    pts = vals.reshape(-1, dim)
    if dim == 2:
        pts = np.column_stack([pts, np.zeros(len(pts))])
    return pts


class GeometryBuilder:
    """Vertex store and GML → CityJSON boundary conversion for one cityObjectMember."""

    def __init__(self, member: etree._Element, path: str | None, stats: dict[str, Any],
                 oriented: bool | None = None):
        self.path = path
        self.stats = stats
        self.chunks: list[np.ndarray] = []  # flat x, y, z runs: one reshape at the end
        self.count = 0
        self.ring_starts: list[int] = []  # first vertex of every ring, in creation order
        self.semantic_of: dict[str, str] = {}  # polygon gml:id → semantic surface type
        # gml:id → Polygon of the boundary surfaces read so far (the reader lists them for
        # their semantics anyway): PLATEAU's lod2Solid xlinks all point there, so the full
        # :attr:`index` walk is only needed on a miss. gml:ids are unique in a document, so
        # both give the same element
        self.boundary_polygons: dict[str, etree._Element] = {}
        self.member = member
        self._index: dict[str, etree._Element] | None = None
        # any OrientableSurface / TexturedSurface: take the slow, orientation-aware walk.
        # The streaming reader already knows (it sees their end events), sparing a walk
        if oriented is None:
            oriented = next(member.iter(*ORIENTED_TAGS), None) is not None
        self.oriented = oriented

    @property
    def index(self) -> dict[str, etree._Element]:
        """gml:id → surface element of the member, built on the first xlink only."""
        if self._index is None:
            index = {el.get(GML_ID): el for el in self.member.iter(*SURFACE_TAGS)}
            index.pop(None, None)  # dropped afterwards: cheaper than a test per element
            index.pop("", None)
            self._index = index
        return self._index

    # vertices --------------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        if not self.chunks:
            return np.zeros((0, 3))
        return np.concatenate(self.chunks).reshape(-1, 3)

    def _ring(self, ring: etree._Element) -> list[int] | None:
        return self._add(ring_coordinates(ring, self.path), ring)

    def _add(self, pts: np.ndarray, el: etree._Element) -> list[int] | None:
        """Store a ring's points (closing point dropped); its vertex indices, None if < 3."""
        if len(pts) > 1 and pts[0].tolist() == pts[-1].tolist():  # tolist: cheaper than .all()
            pts = pts[:-1]
        if len(pts) < 3:
            self.stats["geometry_problems"] += 1
            self.stats["degenerate_rings"] += 1
            return None
        self.chunks.append(pts.ravel())
        self.ring_starts.append(self.count)
        idx = list(range(self.count, self.count + len(pts)))
        self.count += len(pts)
        return idx

    # surfaces ---------------------------------------------------------------------------
    def _poslist_ring(self, pl: etree._Element) -> list[int] | None:
        """Ring indices from a posList that is not a plain list of 3D points."""
        vals = _floats(pl.text, pl, self.path)
        dim = int(pl.get("srsDimension") or 3)
        if dim != 3 or len(vals) % 3:
            return self._ring(pl.getparent())  # unusual: the general path decides / raises
        return self._add(vals.reshape(-1, 3), pl)

    def polygon(self, poly: etree._Element, reverse: bool = False) -> Rings | None:
        """Rings of a gml:Polygon (exterior first); None when the exterior is unusable.

        GML puts the exterior before the interiors, so when every ring is a posList the
        rings are simply the polygon's posLists in document order.
        """
        lists = list(poly.iter(T_POSLIST))
        parsed = _parse_all([lists])
        return self._polygon(poly, lists, parsed[0] if parsed is not None else None, reverse)

    def _polygon(self, poly: etree._Element, lists: list[etree._Element],
                 parsed: list[np.ndarray] | None, reverse: bool = False) -> Rings | None:
        """:meth:`polygon` with the posLists already found (and maybe parsed: ``parsed``)."""
        if lists and len(lists) == len(poly) and poly[0].tag == T_EXTERIOR:
            rings = []
            first = True
            for k, pl in enumerate(lists):
                # _poslist_ring + _add inlined for the common 3D posList ring (hot loop)
                # not parsed: a text _parse_all could not vouch for (strict, raises)
                vals = parsed[k] if parsed is not None else _floats(pl.text, pl, self.path)
                n = len(vals)
                if n % 3 or (pl.get("srsDimension") or "3") != "3":
                    idx = self._poslist_ring(pl)  # unusual: the general path decides / raises
                else:
                    n //= 3
                    if n > 1 and vals[0] == vals[-3] and vals[1] == vals[-2] and \
                            vals[2] == vals[-1]:
                        n -= 1
                    if n < 3:
                        self.stats["geometry_problems"] += 1
                        self.stats["degenerate_rings"] += 1
                        idx = None
                    else:
                        self.chunks.append(vals[:3 * n])
                        c = self.count
                        self.ring_starts.append(c)
                        self.count = c + n
                        idx = list(range(c, c + n))
                if idx is None:
                    if first:
                        return None
                else:
                    rings.append(idx)
                first = False
            return [r[::-1] for r in rings] if reverse else rings
        return self._polygon_general(poly, reverse)

    def _polygon_general(self, poly: etree._Element, reverse: bool = False) -> Rings | None:
        """Any ring encoding (pos, coordinates, GML 2 outer/innerBoundaryIs)."""
        rings: Rings = []
        for child in poly:
            tag = child.tag
            if tag in (T_EXTERIOR, T_OUTER, T_INTERIOR, T_INNER):
                lr = child.find(T_LINEAR_RING)
                if lr is None:
                    continue
                idx = self._ring(lr)
                if idx is None:
                    if tag in (T_EXTERIOR, T_OUTER):
                        return None
                    continue
                if tag in (T_EXTERIOR, T_OUTER):
                    rings.insert(0, idx)
                else:
                    rings.append(idx)
        if not rings:
            return None
        return [r[::-1] for r in rings] if reverse else rings

    def _polygons(self, el: etree._Element, depth: int = 0) -> Iterator[etree._Element]:
        """Polygons under ``el`` in document order, following surfaceMember xlinks.

        One C-level ``iter`` instead of a Python walk over every GML wrapper element; used
        when the member has no OrientableSurface/TexturedSurface (whose orientation matters).
        """
        for node in el.iter(T_POLYGON, T_SURFACE_MEMBER, T_TRIANGLE):
            if node.tag != T_SURFACE_MEMBER:
                yield node
                continue
            href = node.get(XLINK_HREF)
            if href is None or len(node):
                continue
            target = self.index.get(href.lstrip("#"))
            if target is None:
                self.stats["geometry_problems"] += 1
                self.stats["unresolved_xlinks"] += 1
            elif target.tag == T_POLYGON:
                yield target
            elif depth < 8:  # a referenced composite may itself hold xlinks
                yield from self._polygons(target, depth + 1)

    def surfaces(self, el: etree._Element, reverse: bool = False,
                 depth: int = 0) -> Iterator[tuple[str | None, Rings]]:
        """Every polygon under a surface-ish element as (polygon gml:id, rings).

        Follows surfaceMember (inline or ``xlink:href``), CompositeSurface, MultiSurface,
        OrientableSurface (``orientation="-"`` reverses), TexturedSurface, Triangle patches.
        """
        if depth > 32:
            raise InputError("surface references nest too deep (xlink cycle?)", self.path,
                             el.sourceline)
        tag = el.tag
        if tag in (T_POLYGON, T_TRIANGLE):
            rings = self.polygon(el, reverse)
            if rings is not None:
                yield el.get(GML_ID), rings
            return
        href = el.get(XLINK_HREF)
        if href is not None and len(el) == 0:
            target = self.index.get(href.lstrip("#"))
            if target is None:
                self.stats["geometry_problems"] += 1
                self.stats["unresolved_xlinks"] += 1
                return
            yield from self.surfaces(target, reverse, depth + 1)
            return
        if tag == T_ORIENTABLE or etree.QName(tag).localname == T_TEXTURED:
            reverse = reverse ^ (el.get("orientation", "+") == "-")
        for child in el:
            if isinstance(child.tag, str):
                yield from self.surfaces(child, reverse, depth + 1)

    def multi_surface(self, prop: etree._Element) -> tuple[list[Rings], list[str | None]]:
        """Surfaces (and their semantic types, if known) of a MultiSurface-like property."""
        surfaces: list[Rings] = []
        sem: list[str | None] = []
        semantic_of = self.semantic_of
        if self.oriented:
            for gid, rings in self.surfaces(prop):
                surfaces.append(rings)
                sem.append(semantic_of.get(gid) if gid else None)
            return surfaces, sem
        # hot path: one flat loop (no generator layers) over the polygons in document order,
        # then all their posLists parsed with one call (:meth:`_parse_all`)
        nodes: list[etree._Element] = []
        gids: list[str | None | bool] = []  # a polygon's id where known (False: not looked up)
        index = None  # self.index, fetched (and built) at the first miss only
        known = self.boundary_polygons
        for node in prop.iter(T_POLYGON, T_SURFACE_MEMBER, T_TRIANGLE):
            if node.tag == T_SURFACE_MEMBER:
                href = node.get(XLINK_HREF)
                if href is None or len(node):
                    continue
                gid = href.lstrip("#")
                target = known.get(gid)  # a Polygon, if there
                if target is not None:
                    nodes.append(target)
                    gids.append(gid)
                    continue
                if index is None:
                    index = self.index
                target = index.get(gid)
                if target is None:
                    self.stats["geometry_problems"] += 1
                    self.stats["unresolved_xlinks"] += 1
                    continue
                if target.tag != T_POLYGON:  # a referenced composite may itself hold xlinks
                    found = list(self._polygons(target, 1))
                    nodes += found
                    gids += [False] * len(found)
                    continue
                nodes.append(target)
                gids.append(gid)  # the index key is the target's gml:id
                continue
            nodes.append(node)
            gids.append(False)
        lists = [list(node.iter(T_POSLIST)) for node in nodes]
        parsed = _parse_all(lists)
        polygon = self._polygon
        for i, node in enumerate(nodes):
            found_rings = polygon(node, lists[i], parsed[i] if parsed is not None else None)
            if found_rings is not None:
                key = gids[i]
                poly_id = node.get(GML_ID) if key is False else key
                surfaces.append(found_rings)
                sem.append(semantic_of.get(poly_id) if isinstance(poly_id, str) and poly_id
                           else None)
        return surfaces, sem

    def solid(self, solid: etree._Element) -> tuple[list[list[Rings]], list[list[str | None]]]:
        """Shells of a gml:Solid: exterior first, then interior shells."""
        shells: list[list[Rings]] = []
        sems: list[list[str | None]] = []
        for child in solid:
            if child.tag in (T_EXTERIOR, T_INTERIOR):
                surfaces, sem = self.multi_surface(child)
                if surfaces:
                    if child.tag == T_EXTERIOR:
                        shells.insert(0, surfaces)
                        sems.insert(0, sem)
                    else:
                        shells.append(surfaces)
                        sems.append(sem)
        return shells, sems


_JSON_NUMBER_BYTES = b"0123456789eE+-. ,nul"  # all that ",null,".join(texts) may hold


def _json_numbers(texts: list[str]) -> np.ndarray | None:
    """:func:`_parse_all`'s flat array (a nan after each text) by ``orjson.loads``, or None.

    Numbers as JSON (single-space separated digits, no sign, dot or exponent of their own
    that JSON forbids) parsed by orjson's correctly rounded reader: the very doubles strtod
    gives (checked on all 4.7 M coordinates of the corpus and 300 k hard cases), at about a
    fifth of ``np.fromstring``'s cost. Anything else (other whitespace, ``+1``, ``.5``,
    ``-0``, whose sign JSON drops, letters, commas) returns None: ``np.fromstring`` decides.
    """
    joined = ",null,".join([t.strip() for t in texts])
    # bytes.translate deletes the allowed bytes in C, ~7x cheaper than a regex search for
    # any other character (a non-ASCII one leaves its UTF-8 bytes behind)
    if joined.count("n") != len(texts) - 1 or joined.count(",") != 2 * len(texts) - 2 or \
            joined.encode().translate(None, _JSON_NUMBER_BYTES):
        return None
    doc = "[" + joined.replace(" ", ",") + ",null]"
    if "-0," in doc:
        return None
    try:
        return np.array(orjson.loads(doc), dtype=float64)
    except (orjson.JSONDecodeError, ValueError, TypeError):
        return None


def _parse_all(lists: list[list[etree._Element]]) -> list[list[np.ndarray]] | None:
    """Every posList text of one or many polygons parsed by one ``np.fromstring`` call, split
    back per posList (views); None when that cannot be done exactly, and each ring is then
    parsed on its own by :func:`_floats` (which also raises the one-line error).

    The texts are joined with ``nan`` separators and one more ``nan`` closes the last: with
    no other ``n`` in any text (no nan/inf of their own), a full parse gives exactly one nan
    per text and ends with one, while a bad token raises (recent NumPy) or stops fromstring
    early (older NumPy: a DeprecationWarning, left to the default filters), and so loses at
    least the closing nan.
    Saves the per-call cost of ~15 separate parses per building, and a warnings context.
    """
    texts = [pl.text or "" for ls in lists for pl in ls]
    if not texts:
        return None
    flat = _json_numbers(texts)
    if flat is None:
        joined = " nan ".join(texts) + " nan"
        if joined.count("n") != 2 * len(texts):
            return None
        try:
            flat = fromstring(joined, dtype=float64, sep=" ")
        except (ValueError, DeprecationWarning):  # DeprecationWarning: filters made it one
            return None
    seps = np.flatnonzero(np.isnan(flat))
    if len(seps) != len(texts) or seps[-1] != len(flat) - 1:
        return None
    bounds = seps.tolist()
    out: list[list[np.ndarray]] = []
    a = 0
    k = 0
    for ls in lists:
        arrs = []
        for _ in ls:
            b = bounds[k]
            arrs.append(flat[a:b])
            a = b + 1
            k += 1
        out.append(arrs)
    return out


def semantics(values: list[Any]) -> dict[str, Any] | None:
    """CityJSON semantics for nested per-surface type lists (None where no type is known)."""
    types: dict[str, int] = {}  # type → its index, in first-seen order
    mapped = _semantic_values(values, types)
    if not types:
        return None
    return {"surfaces": [{"type": t} for t in types], "values": mapped}


def _semantic_values(values: list[Any], types: dict[str, int]) -> list[Any]:
    """``values`` with every type replaced by its index in ``types`` (added when new).

    A module-level function, not a closure: a self-referencing nested function is a
    reference cycle per call, i.e. garbage only the cyclic GC can free.
    """
    return [_semantic_values(v, types) if isinstance(v, list)
            else None if v is None else types.setdefault(v, len(types)) for v in values]
