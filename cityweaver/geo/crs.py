"""CRS handling for CityGML input: srsName parsing and the output CRS decision.

CityGML files name their CRS in free-ish text (``srsName``). We accept the EPSG spellings
(``EPSG:N``, ``urn:ogc:def:crs:EPSG::N``, the OGC http URIs, compound URNs) and the German AdV
URNs through :data:`ADV_CRS`, one table. Everything is reduced to an EPSG code so that pyproj
(no network, no grids) can do the rest.

Output convention (``--crs auto``): geographic input (PLATEAU: EPSG:6697 = JGD2011 lat, lon +
JGD2011 vertical height) is projected to the JGD2011 plane-rectangular zone containing the data,
written x = easting, y = northing, z = height in metres (compound EPSG 10162-10174 for zones
I-XIII; horizontal 6682-6687 for the remote-island zones XIV-XIX, which have no compound code).
Projected metric input is kept as it is. ``--crs keep`` keeps the input CRS (x = lon, y = lat
for 6697); ``--crs EPSG:N`` reprojects to N.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from cityweaver.errors import InputError

if TYPE_CHECKING:
    from pyproj import Transformer

# German AdV CRS URNs (AdV-CRS-Registry) → (horizontal EPSG, vertical EPSG or None, name).
# The height system is kept for the metadata: EPSG has no compound code for UTM + DHHN2016.
ADV_CRS: dict[str, tuple[int, int | None]] = {
    "ETRS89_UTM32": (25832, None),
    "ETRS89_UTM33": (25833, None),
    "ETRS89_UTM31": (25831, None),
    "DE_DHDN_3GK2": (31466, None),
    "DE_DHDN_3GK3": (31467, None),
    "DE_DHDN_3GK4": (31468, None),
    "DE_DHDN_3GK5": (31469, None),
    "DE_DHHN2016_NH": (0, 7837),
    "DE_DHHN92_NH": (0, 5783),
    "DE_DHHN85_NN": (0, 5784),
    "DE_DHHN12_NH": (0, 5783),
}

# Compound codes that EPSG defines for a (horizontal, vertical) pair we meet in AdV URNs.
COMPOUND = {(25832, 5783): 5555, (25833, 5783): 5556, (25831, 5783): 5554,
            (28992, 5709): 7415}

# JGD2011 plane-rectangular zones: (origin lat, origin lon, horizontal EPSG, compound EPSG).
JGD2011_ZONES: dict[int, tuple[float, float, int, int | None]] = {
    1: (33.0, 129.5, 6669, 10162), 2: (33.0, 131.0, 6670, 10163),
    3: (36.0, 132 + 10 / 60, 6671, 10164), 4: (33.0, 133.5, 6672, 10165),
    5: (36.0, 134 + 20 / 60, 6673, 10166), 6: (36.0, 136.0, 6674, 10167),
    7: (36.0, 137 + 10 / 60, 6675, 10168), 8: (36.0, 138.5, 6676, 10169),
    9: (36.0, 139 + 50 / 60, 6677, 10170), 10: (40.0, 140 + 50 / 60, 6678, 10171),
    11: (44.0, 140.25, 6679, 10172), 12: (44.0, 142.25, 6680, 10173),
    13: (44.0, 144.25, 6681, 10174), 14: (26.0, 142.0, 6682, None),
    15: (26.0, 127.5, 6683, None), 16: (26.0, 124.0, 6684, None),
    17: (26.0, 131.0, 6685, None), 18: (20.0, 136.0, 6686, None),
    19: (26.0, 154.0, 6687, None),
}

# Prefecture code (JIS X 0401) → its main plane-rectangular zone (MLIT notice 1 Oct 2002).
# Prefectures split over several zones (Hokkaido, Tokyo's islands, Kagoshima, Okinawa) are
# refined by position in :func:`jgd2011_zone`.
PREFECTURE_ZONE = {
    1: 12, 2: 10, 3: 10, 4: 10, 5: 10, 6: 10, 7: 9, 8: 9, 9: 9, 10: 9, 11: 9, 12: 9, 13: 9,
    14: 9, 15: 8, 16: 7, 17: 7, 18: 6, 19: 8, 20: 8, 21: 7, 22: 8, 23: 7, 24: 6, 25: 6,
    26: 6, 27: 6, 28: 5, 29: 6, 30: 6, 31: 5, 32: 3, 33: 5, 34: 3, 35: 3, 36: 4, 37: 4,
    38: 4, 39: 4, 40: 2, 41: 2, 42: 1, 43: 2, 44: 2, 45: 2, 46: 2, 47: 15,
}

_EPSG_PATTERNS = [
    re.compile(r"^EPSG:+(\d+)$", re.IGNORECASE),
    re.compile(r"^urn:(?:x-)?ogc:def:crs:EPSG:(?:[\d.]*:)?(\d+)$", re.IGNORECASE),
    re.compile(r"^https?://www\.opengis\.net/def/crs/EPSG/[\d.]+/(\d+)$", re.IGNORECASE),
    re.compile(r"^https?://www\.opengis\.net/gml/srs/epsg\.xml#(\d+)$", re.IGNORECASE),
]


@dataclass(frozen=True)
class SourceCRS:
    """What an srsName says: the EPSG code to hand pyproj, and the parts it is made of."""

    srs_name: str
    epsg: int
    horizontal: int
    vertical: int | None = None

    @property
    def geographic(self) -> bool:
        return _crs_info(self.horizontal)[0]


@lru_cache(maxsize=64)
def _crs_info(epsg: int) -> tuple[bool, bool]:
    """(is geographic, known to pyproj) for an EPSG code, cached: pyproj lookups are slow."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_epsg(epsg)
    except CRSError:
        return False, False
    geo = crs.is_geographic
    if crs.is_compound:
        geo = crs.sub_crs_list[0].is_geographic
    return geo, True


@lru_cache(maxsize=64)
def horizontal_epsg(code: int) -> int:
    """The horizontal part of a compound EPSG code (the code itself otherwise), cached."""
    from pyproj import CRS

    crs = CRS.from_epsg(code)
    if crs.is_compound:
        return int(crs.sub_crs_list[0].to_epsg() or code)
    return code


def is_geographic(epsg: int | None) -> bool:
    """Whether an EPSG code (or a compound's horizontal part) is geographic, in degrees.

    The one answer to the question for the whole package: the writer's quantisation, the
    reader's tolerances, the renderer's shading and generate's "needs metres" guard all ask
    here. None (no CRS) and codes pyproj does not know count as projected metres.
    """
    return epsg is not None and _crs_info(int(epsg))[0]


def _known(epsg: int) -> bool:
    return _crs_info(epsg)[1]


def parse_epsg_option(text: str) -> int:
    """``EPSG:N`` (or a bare N) as given on the command line → N; anything else is an error."""
    m = re.fullmatch(r"(?:EPSG:)?(\d+)", text.strip(), re.IGNORECASE)
    if not m or not _known(int(m.group(1))):
        raise InputError(f"unknown CRS {text!r}: expected EPSG:N with a code pyproj knows")
    return int(m.group(1))


def _parse_adv(name: str) -> SourceCRS | None:
    """``urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016`` → 25832 + DHHN2016 (7837)."""
    if not name.lower().startswith("urn:adv:crs:"):
        return None
    horizontal, vertical = 0, None
    for part in name[len("urn:adv:crs:"):].split("*"):
        h, v = ADV_CRS.get(part, (0, None))
        horizontal = h or horizontal
        vertical = v or vertical
    if not horizontal:
        return None
    compound = COMPOUND.get((horizontal, vertical), horizontal) if vertical else horizontal
    return SourceCRS(name, compound, horizontal, vertical)


def _single_epsg(text: str) -> int | None:
    for pat in _EPSG_PATTERNS:
        m = pat.match(text.strip())
        if m:
            return int(m.group(1))
    return None


def parse_srs_name(name: str, path: str | None = None) -> SourceCRS:
    """An srsName → :class:`SourceCRS`; an unknown one is an :class:`InputError` naming it."""
    text = name.strip()
    adv = _parse_adv(text)
    if adv is not None:
        return adv
    compound = re.match(r"^urn:(?:x-)?ogc:def:crs,(.+)$", text, re.IGNORECASE)
    if compound:
        codes = [int(c) for c in re.findall(r"crs:EPSG:[\d.]*:(\d+)", compound.group(1),
                                            re.IGNORECASE)]
        if len(codes) == 2 and all(_known(c) for c in codes):
            return SourceCRS(text, COMPOUND.get((codes[0], codes[1]), codes[0]), codes[0],
                             codes[1])
    else:
        code = _single_epsg(text)
        if code is not None and _known(code):
            return SourceCRS(text, code, horizontal_epsg(code))
    raise InputError(f"unknown srsName {name!r}; give the CRS with --crs-override EPSG:N", path)


def jgd2011_zone(lat: float, lon: float, prefecture: int | None = None) -> int:
    """The JGD2011 plane-rectangular zone number (1-19) for a point (and its prefecture).

    Zones follow prefecture borders, so the prefecture decides where it is known; far-off
    islands (Ogasawara, Okinawa's east/west groups, Hokkaido's east/west) are then refined by
    position. Without a prefecture, the zone whose origin is nearest wins.
    """
    if prefecture in PREFECTURE_ZONE:
        zone = PREFECTURE_ZONE[prefecture]
        if prefecture == 13 and lat < 28.0:  # Tokyo's Ogasawara islands
            return 19 if lon > 150 else 18 if lat < 22 else 14
        if prefecture == 47:
            return 16 if lon < 126 else 17 if lon > 130 else 15
        if prefecture == 1:
            return 11 if lon < 141.3 else 13 if lon > 143.3 else 12
        return zone
    best, best_d = 9, np.inf
    for zone, (olat, olon, _, _) in JGD2011_ZONES.items():
        d = (lat - olat) ** 2 * 0.25 + (lon - olon) ** 2
        if d < best_d:
            best, best_d = zone, d
    return best


def zone_epsg(zone: int) -> int:
    """Compound EPSG (horizontal where EPSG defines no compound) of a JGD2011 zone."""
    _, _, horizontal, compound = JGD2011_ZONES[zone]
    return compound or horizontal


def _zone_pipeline(target_epsg: int) -> str | None:
    """The PROJ pipeline from JGD2011 lat, lon (+ height) to the JGD2011 zone ``target_epsg``
    (as :func:`zone_epsg` gives it), None for any other code. Origins with 15 significant
    digits, as PROJ's EPSG database holds them (132°10' is 132.166666666667 there)."""
    zone = next((z for z in JGD2011_ZONES if zone_epsg(z) == target_epsg), None)
    if zone is None:
        return None
    lat, lon = JGD2011_ZONES[zone][:2]
    return ("+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=tmerc "
            f"+lat_0={lat:.15g} +lon_0={lon:.15g} +k=0.9999 +x_0=0 +y_0=0 +ellps=GRS80")


def _transformer(source_epsg: int, target_epsg: int) -> Transformer:
    """An always_xy pyproj Transformer from ``source_epsg`` to ``target_epsg``.

    PLATEAU's JGD2011 (EPSG:6697) → plane-rectangular zone is built from its pipeline: the one
    ``from_crs`` picks, minus PROJ's search of its operation database (~5 ms per input file,
    a few per cent of reading a 4 MB PLATEAU file). Tests check that both give bit-identical
    coordinates in all 19 zones; every other pair goes through ``from_crs``.
    """
    from pyproj import Transformer

    pipeline = _zone_pipeline(target_epsg) if source_epsg == 6697 else None
    if pipeline is not None:
        return Transformer.from_pipeline(pipeline)
    return Transformer.from_crs(source_epsg, target_epsg, always_xy=True)


class Reprojector:
    """Transforms (n, 3) arrays from the source CRS to the output CRS with x = east, y = north.

    ``always_xy`` makes pyproj take and give (lon, lat) / (easting, northing) whatever the EPSG
    axis order is; we swap the GML (lat, lon) order of geographic sources ourselves.
    """

    def __init__(self, source: SourceCRS, target_epsg: int):
        self.source_epsg = source.epsg
        self.target_epsg = target_epsg
        self.swap_input = source.geographic  # GML lists lat, lon for EPSG geographic CRSs
        self.identity = source.epsg == target_epsg
        self.swap_output = self.identity and source.geographic
        self._tr = None if self.identity else _transformer(source.epsg, target_epsg)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        if len(pts) == 0:
            return pts
        if self.identity:
            return pts[:, [1, 0, 2]] if self.swap_output else pts
        # one contiguous (3, n) copy transformed in place: no per-axis buffer copies in pyproj
        # (the fancy index already makes it; astype would copy it once more)
        xyz = np.ascontiguousarray(pts.T[[1, 0, 2] if self.swap_input else [0, 1, 2]],
                                   dtype=np.float64)
        assert self._tr is not None  # None only for the identity, handled above
        self._tr.transform(xyz[0], xyz[1], xyz[2], inplace=True)
        return np.ascontiguousarray(xyz.T)


def choose_target(source: SourceCRS, crs: str, lat_lon: tuple[float, float] | None,
                  prefecture: int | None) -> int:
    """The output EPSG for ``--crs auto|keep|EPSG:N`` given the first building's position."""
    mode = crs.strip().lower()
    if mode == "keep":
        return source.epsg
    if mode != "auto":
        return parse_epsg_option(crs)
    if not source.geographic:
        return source.epsg
    if source.horizontal in (6668, 6697) and lat_lon is not None:
        return zone_epsg(jgd2011_zone(lat_lon[0], lat_lon[1], prefecture))
    if lat_lon is not None:  # any other geographic CRS: the UTM zone of the data
        lat, lon = lat_lon
        zone = int((lon + 180) // 6) + 1
        return (32600 if lat >= 0 else 32700) + zone
    return source.epsg


__all__ = [
    "ADV_CRS",
    "Reprojector",
    "SourceCRS",
    "choose_target",
    "horizontal_epsg",
    "is_geographic",
    "jgd2011_zone",
    "parse_epsg_option",
    "parse_srs_name",
    "zone_epsg",
]
