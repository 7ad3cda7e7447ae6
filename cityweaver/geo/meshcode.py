"""JIS X 0410 regional mesh codes (地域メッシュ) ↔ latitude/longitude bounds.

PLATEAU files and many Japanese orthophoto tiles are named by these codes, so a tile's extent
follows from its name alone. Codes are hierarchical:

=========  ======  ==========================  ==============
digits     order   cell (lat × lon)            about
=========  ======  ==========================  ==============
4          1st     40' × 1°                    80 km
6          2nd     5' × 7'30"                  10 km
8          3rd     30" × 45"                   1 km
9          half    15" × 22.5"                 500 m
10         quarter 7.5" × 11.25"               250 m
11         eighth  3.75" × 5.625"              125 m
=========  ======  ==========================  ==============

Digits 9–11 each pick a quadrant: 1 = SW, 2 = SE, 3 = NW, 4 = NE. Coordinates are JGD2011
geographic (EPSG:6668; the horizontal part of PLATEAU's EPSG:6697), degrees.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from cityweaver.errors import InputError

# (lat size, lon size) in degrees of a cell of each code length.
_CELL = {
    4: (40 / 60, 1.0),
    6: (5 / 60, 7.5 / 60),
    8: (30 / 3600, 45 / 3600),
    9: (15 / 3600, 22.5 / 3600),
    10: (7.5 / 3600, 11.25 / 3600),
    11: (3.75 / 3600, 5.625 / 3600),
}
LENGTHS = tuple(_CELL)
_NAME_RE = re.compile(r"^(\d{4}|\d{6}|\d{8,11})(?:$|[_\-.])")
# the mesh system's domain: 1st-order lat digits 2 numbers, lon 100..199 degrees
_LAT_RANGE = (0.0, 66.66)
_LON_RANGE = (100.0, 180.0)


@dataclass(frozen=True)
class MeshBounds:
    """A mesh cell: south-west and north-east corners, degrees (lat, lon)."""

    code: str
    south: float
    west: float
    north: float
    east: float

    @property
    def center(self) -> tuple[float, float]:
        """(lat, lon) of the cell centre."""
        return (self.south + self.north) / 2, (self.west + self.east) / 2


def is_meshcode(code: str) -> bool:
    """Whether ``code`` is syntactically a JIS X 0410 code of a supported length."""
    try:
        _parse(code)
    except ValueError:
        return False
    return True


def _parse(code: str) -> tuple[float, float]:
    """South-west corner (lat, lon) of ``code``; ValueError when it is not a valid code."""
    if not code.isdigit() or len(code) not in _CELL:
        raise ValueError(f"not a mesh code: {code!r}")
    d = [int(c) for c in code]
    lat = (d[0] * 10 + d[1]) / 1.5
    lon = 100.0 + d[2] * 10 + d[3]
    if len(code) >= 6:
        if d[4] > 7 or d[5] > 7:
            raise ValueError(f"not a mesh code (2nd-order digits 0-7): {code!r}")
        lat += d[4] * _CELL[6][0]
        lon += d[5] * _CELL[6][1]
    if len(code) >= 8:
        lat += d[6] * _CELL[8][0]
        lon += d[7] * _CELL[8][1]
    for i, n in ((8, 9), (9, 10), (10, 11)):
        if len(code) > i:
            q = d[i]
            if q not in (1, 2, 3, 4):
                raise ValueError(f"not a mesh code (digit {i + 1} must be 1-4): {code!r}")
            lat += (q >= 3) * _CELL[n][0]
            lon += (q in (2, 4)) * _CELL[n][1]
    return lat, lon


def bounds(code: str) -> MeshBounds:
    """The lat/lon bounds of a mesh code (4, 6, 8, 9, 10 or 11 digits)."""
    try:
        south, west = _parse(str(code))
    except ValueError as e:
        raise InputError(str(e)) from None
    dlat, dlon = _CELL[len(code)]
    return MeshBounds(str(code), south, west, south + dlat, west + dlon)


def from_latlon(lat: float, lon: float, digits: int = 8) -> str:
    """The mesh code of the given length containing (lat, lon)."""
    if digits not in _CELL:
        raise ValueError(f"mesh codes have {', '.join(map(str, LENGTHS))} digits, not {digits}")
    if not (_LAT_RANGE[0] <= lat < _LAT_RANGE[1] and _LON_RANGE[0] <= lon < _LON_RANGE[1]):
        raise ValueError(f"({lat}, {lon}) is outside the JIS X 0410 mesh domain")
    # work in integer units of the smallest cell to avoid float drift at cell edges
    eps = 1e-9
    p = math.floor(lat * 1.5 + eps)
    u = math.floor(lon - 100 + eps)
    code = f"{p:02d}{u:02d}"
    rlat, rlon = lat - p / 1.5, lon - 100 - u
    for n, base in ((6, 8), (8, 10)):
        if digits < n:
            return code
        dlat, dlon = _CELL[n]
        q = min(base - 1, math.floor(rlat / dlat + eps))
        v = min(base - 1, math.floor(rlon / dlon + eps))
        code += f"{q}{v}"
        rlat, rlon = rlat - q * dlat, rlon - v * dlon
    for n in (9, 10, 11):
        if digits < n:
            return code
        dlat, dlon = _CELL[n]
        north = rlat >= dlat - eps * dlat
        east = rlon >= dlon - eps * dlon
        code += str(1 + int(east) + 2 * int(north))
        rlat -= north * dlat
        rlon -= east * dlon
    return code


def code_from_name(name: str) -> str | None:
    """The mesh code a file name starts with (``53394525.png``, ``52350302_bldg_6697_op.gml``).

    Only leading digit runs of a valid code length that parse as a code are accepted, so an
    arbitrary number is not mistaken for a cell.
    """
    stem = name.rsplit("/", 1)[-1]
    m = _NAME_RE.match(stem)
    if not m:
        return None
    code = m.group(1)
    return code if is_meshcode(code) else None


def cell_size_m(code_len: int, lat: float) -> tuple[float, float]:
    """Approximate (width east-west, height north-south) of a cell in metres at ``lat``."""
    dlat, dlon = _CELL[code_len]
    m_lat = 111_132.954 - 559.822 * math.cos(2 * math.radians(lat))
    m_lon = 111_412.84 * math.cos(math.radians(lat))
    return dlon * m_lon, dlat * m_lat


__all__ = [
    "LENGTHS",
    "MeshBounds",
    "bounds",
    "cell_size_m",
    "code_from_name",
    "from_latlon",
    "is_meshcode",
]
