"""What a prior map renders: the build's settings (`PriorConfig`), the area, and the places and headings of its views.

A prior build (`skyloc.sim.prior`) renders a nadir view at every place of a lattice `spacing_m` apart inside the
raster (and the area, a GeoJSON or CSV polygon), gathered by the map's cells, at each of `headings_for`. Checked
before anything is rendered, so a bad setting is one clear error.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from rasterio.errors import RasterioError
from rasterio.warp import transform as warp_transform

from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.flight import Anchor
from skyloc.sim.render import Ortho
from skyloc.submap import Cell, cell_of

MAX_ALTITUDE_M = 20_000.0  # above this a "flight height" is not one (a typo: feet, or centimetres)
MIN_ALTITUDE_M = 5.0


@dataclass
class PriorConfig:
    """Every option of a prior build: the planned flight's camera and height, the grid of views, the ground."""

    altitude_m: float = 80.0  # planned height above ground
    fov_deg: float = 60.0  # horizontal field of view of the views (the flight camera's)
    image_size: tuple[int, int] = (512, 384)  # width, height of a view, pixels
    spacing_m: float | None = None  # between places; None: 40 % of the footprint's shorter side
    headings_deg: tuple[float, ...] | None = None  # the views' yaw (image "up" azimuth) at every place; None: 0°
    # when the map learns every quarter turn (descriptor.learn_rotations), else 0° and 90°
    ground_alt: float = 0.0  # altitude of the flat ground (same datum as the flights' alt)
    area: Path | None = None  # GeoJSON polygon(s) or CSV lat,lon of a polygon's vertices; None: the whole raster
    dem: Path | None = None  # a DEM/DSM raster (metres, same datum as ground_alt) for the ground under each view
    workers: int = 1
    ray: str | None = None  # a Ray cluster's address: cells rendered in its tasks (the raster readable there)


def footprint(config: PriorConfig) -> tuple[float, float]:
    """Ground width and height (metres) of a nadir view at the planned height."""
    width = 2.0 * config.altitude_m * math.tan(math.radians(config.fov_deg) / 2.0)
    return width, width * config.image_size[1] / config.image_size[0]


def check(config: PriorConfig) -> None:
    if not MIN_ALTITUDE_M <= config.altitude_m <= MAX_ALTITUDE_M:
        raise SkylocError(f"prior: altitude {config.altitude_m!r} m is not a flight height above ground "
                          f"({MIN_ALTITUDE_M:g}–{MAX_ALTITUDE_M:g} m)")
    if not 1 <= config.fov_deg <= 150:
        raise SkylocError(f"prior: fov {config.fov_deg!r}° must be in [1, 150]")
    if min(config.image_size) < 64:
        raise SkylocError(f"prior: view size {config.image_size} is too small (at least 64 px a side)")
    if config.spacing_m is not None and not config.spacing_m > 0:
        raise SkylocError(f"prior: spacing {config.spacing_m!r} m must be > 0")
    if (config.headings_deg is not None and not config.headings_deg) or config.workers < 1:
        raise SkylocError("prior: at least one heading and one worker are needed")


def raster_date(path: Path) -> str | None:
    """The acquisition date of a raster, when its tags or its file name say (YYYY-MM-DD), else None."""
    try:
        with rasterio.open(path) as ds:
            tags = ds.tags()
    except RasterioError:
        tags = {}
    for key in ("ACQUISITION_DATE", "ACQUISITIONDATE", "DATE", "TIFFTAG_DATETIME"):
        m = re.search(r"((?:19|20)\d\d)[-:/]?(\d\d)[-:/]?(\d\d)", tags.get(key, ""))
        if m:
            return "-".join(m.groups())
    m = re.search(r"(?<!\d)((?:19|20)\d\d)-?(0[1-9]|1[0-2])-?(0[1-9]|[12]\d|3[01])(?!\d)", Path(path).stem)
    return "-".join(m.groups()) if m else None


def read_area(path: Path) -> list[np.ndarray]:
    """Polygons (each (k, 2) lon, lat) from a GeoJSON file (Polygon, MultiPolygon, Feature[Collection]) or a
    CSV with columns lat,lon (one polygon's vertices)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SkylocError(f"{path}: cannot read the area file ({exc})") from None
    polygons: list[np.ndarray] = []
    if path.suffix.lower() in (".json", ".geojson"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SkylocError(f"{path}: area is not valid GeoJSON ({exc})") from None
        stack = [data]
        while stack:
            item = stack.pop()
            kind = item.get("type") if isinstance(item, dict) else None
            if kind == "FeatureCollection":
                stack.extend(item.get("features", []))
            elif kind == "Feature":
                stack.append(item.get("geometry") or {})
            elif kind == "Polygon":
                polygons.append(np.asarray(item["coordinates"][0], float)[:, :2])
            elif kind == "MultiPolygon":
                polygons.extend(np.asarray(p[0], float)[:, :2] for p in item["coordinates"])
    else:
        rows = [r.split(",") for r in text.splitlines() if r.strip()]
        header = [h.strip().lower() for h in rows[0]] if rows else []
        if "lat" not in header or "lon" not in header:
            raise SkylocError(f"{path}: an area CSV needs a header with columns lat,lon")
        try:
            polygons.append(np.array([[float(r[header.index("lon")]), float(r[header.index("lat")])]
                                      for r in rows[1:]]))
        except (ValueError, IndexError):
            raise SkylocError(f"{path}: a lat/lon of the area is not a number") from None
    polygons = [p for p in polygons if len(p) >= 3]
    if not polygons:
        raise SkylocError(f"{path}: no polygon of at least three vertices in the area file")
    return polygons


def plan(ortho: Ortho, anchor: Anchor, config: PriorConfig, cell_m: float,
         area: list[np.ndarray] | None = None) -> tuple[dict[Cell, list[np.ndarray]], float]:
    """Places (ENU east, north about the anchor) by cell: a lattice `spacing` apart about the anchor, inside the
    raster's bounds (and the area), the ones whose views might all be valid; and the spacing."""
    width, height = footprint(config)
    spacing = config.spacing_m or 0.4 * min(width, height)
    h, w = ortho.valid.shape
    corners = ortho.px_to_crs @ np.array([[0, w - 1, w - 1, 0], [0, 0, h - 1, h - 1], [1, 1, 1, 1]], float)
    lon, lat = warp_transform(ortho.crs, "EPSG:4326", corners[0].tolist(), corners[1].tolist())
    en = anchor.to_enu(np.array(lat), np.array(lon), anchor.alt)[:, :2]
    lo, hi = np.floor(en.min(0) / spacing), np.ceil(en.max(0) / spacing)
    ge, gn = np.meshgrid(np.arange(lo[0], hi[0] + 1) * spacing, np.arange(lo[1], hi[1] + 1) * spacing)
    places = np.stack([ge.ravel(), gn.ravel()], -1)
    inside = _in_polygon(places, en)
    if area is not None:
        polys = [anchor.to_enu(p[:, 1], p[:, 0], anchor.alt)[:, :2] for p in area]
        inside &= np.any([_in_polygon(places, p) for p in polys], axis=0)
        if not inside.any():
            raise SkylocError("prior: the area lies outside the raster")
    cells: dict[Cell, list[np.ndarray]] = {}
    for p in places[inside]:
        cells.setdefault(cell_of(p, cell_m), []).append(p)
    return dict(sorted(cells.items())), spacing


def _in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as Polygon

    return Polygon(polygon).contains_points(points)


def headings_for(prior: PriorConfig, config: Config) -> tuple[float, ...]:
    """The headings rendered at each place (see `PriorConfig.headings_deg`)."""
    if prior.headings_deg is not None:
        return tuple(prior.headings_deg)
    return (0.0,) if 90 in config.descriptor.learn_rotations else (0.0, 90.0)
