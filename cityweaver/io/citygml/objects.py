"""One CityGML Building (with its BuildingParts and BuildingInstallations) → CityJSON objects.

:class:`ObjectConverter` walks a ``bldg:Building`` element: each property is classified once
per distinct tag (:func:`_prop_kind`, a dict lookup afterwards), attributes go to
:class:`~cityweaver.io.citygml.attributes.AttributeReader`, geometries to the member's
:class:`~cityweaver.io.citygml.geometry.GeometryBuilder`, parts and installations become child
objects with ``parents`` / ``children``.
"""

from __future__ import annotations

import re
from functools import lru_cache
from typing import Any

from lxml import etree

from cityweaver.io.citygml.attributes import ELEMENTS, AttributeReader, address_text, is_uro
from cityweaver.io.citygml.geometry import (
    GML,
    GML_ID,
    T_POLYGON,
    T_SURFACE_MEMBER,
    XLINK_HREF,
    GeometryBuilder,
    Rings,
    semantics,
)
from cityweaver.io.citygml.tags import BLDG_NS, CORE_NS, GEN_NS, local_name, namespace, split_tag

CJ_TYPES = {"Building": "Building", "BuildingPart": "BuildingPart",
            "BuildingInstallation": "BuildingInstallation"}
SEMANTIC_TYPES = {"RoofSurface", "WallSurface", "GroundSurface", "ClosureSurface",
                  "OuterCeilingSurface", "OuterFloorSurface", "FloorSurface",
                  "InteriorWallSurface", "CeilingSurface", "Window", "Door"}
GEOM_PROP = re.compile(r"^lod(\d)(Solid|MultiSurface|FootPrint|RoofEdge|Geometry|MultiCurve|"
                       r"TerrainIntersection|ImplicitRepresentation)$")
SKIPPED = {"interiorBuildingInstallation", "interiorRoom", "appearance",
           "generalizesTo", "boundedBy_envelope"}


@lru_cache(maxsize=256)
def _geom_prop(name: str) -> re.Match[str] | None:
    """``lod2Solid`` → match (LoD, kind); cached, the same few names repeat all file long."""
    return GEOM_PROP.match(name)



# What ObjectConverter._property does with a property element (plain ints: an Enum member
# lookup costs more than the dispatch it would name)
(P_URO, P_GEN, P_GEOM, P_BOUNDED, P_ATTR, P_CHILDREN, P_TEXT, P_ADDRESS, P_SKIPPED, P_UNKNOWN,
 P_IGNORED) = range(11)
# P_GEOM arg: (LoD, geometry kind); P_ATTR: a bldg/core thematic attribute (or unknown, says
# AttributeReader); P_CHILDREN arg: the child object's local name; P_TEXT: gml:name /
# gml:description (arg: the attribute name); P_IGNORED: gml:boundedBy (the envelope)


_PROP_KIND: dict[str, tuple[int, Any]] = {}  # property tag → (P_*, arg); few distinct tags


def _prop_kind(tag: str) -> tuple[int, Any]:
    """Classify a property tag once, so the per-element dispatch is one dict lookup."""
    ns, name = split_tag(tag)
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
    name = local_name(tag)
    m = _geom_prop(name)
    kind = int(m.group(1)) if m and m.group(2) == "MultiSurface" else \
        "opening" if name == "opening" else None
    _SURFACE_PROP[tag] = kind
    return kind



class ObjectConverter:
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
                         if isinstance(c.tag, str) and local_name(c.tag) == arg]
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
        prefix = el.prefix or namespace(el.tag)
        self.stats["unknown_tags"][f"{prefix}:{local_name(el.tag)}"] += 1

    # geometry ----------------------------------------------------------------------------------
    def _semantic_index(self, bounded: list[etree._Element]) -> dict[int, list]:
        """Map boundary polygons to their semantic type; group boundary surfaces by LoD."""
        by_lod: dict[int, list] = {}
        known = self.geom.boundary_polygons
        for surface in bounded:
            stype = local_name(surface.tag)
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
                    # what xlinks resolve to (see geometry)
                    known.update(zip(gids, polygons, strict=True))
                elif lod == "opening":
                    for opening in prop:
                        if isinstance(opening.tag, str):
                            self._semantic_index([opening])
        known.pop(None, None)  # type: ignore[call-overload]  # gids holds None for id-less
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
        name = local_name(body.tag)
        sems: list[Any]  # per shell (Solid) or per solid and shell, the surfaces' types
        if name == "Solid":
            shells, sems = self.geom.solid(body)
            if not shells:
                return None
            g: dict[str, Any] = {"type": "Solid", "lod": str(lod), "boundaries": shells}
            self.stats["surfaces"] += sum(len(s) for s in shells)
        elif name in ("CompositeSolid", "MultiSolid"):
            solids: list[list[list[Rings]]] = []
            sems = []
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

