"""A procedural, deterministic orthophoto of farmland: skyloc's default world, generated, never downloaded.

The image is SYNTHETIC: it depicts no real place. It imitates what makes real aerial views recognisable
from a few hundred metres up: a patchwork of fields (crops, ploughed soil, meadows, vineyards, orchards, woods;
row stripes and tramlines at field-specific orientations and colours) with grassy margins and hedgerows, a
meandering river with banks and riparian trees, curved roads and farm tracks, villages and farmsteads (roofs
with a lit and a shaded slope, cast shadows), scattered trees, and the fine texture of real ground at 1–4 m (clumps, soil, stones) that local features
need. Two places 100 m apart look different.

Geo-referencing is arbitrary but fixed: UTM zone 31N (EPSG:32631, WGS-84), upper-left corner at easting
498 000 m, northing 4 986 000 m, i.e. near 45.0°N 3.0°E (Massif Central, France); the default world is
2.0 × 1.5 km at 0.5 m per pixel (4000 × 3000 px). Sun from the south-south-east, 50° up.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.crs import CRS
from rasterio.errors import RasterioError
from rasterio.transform import Affine

from skyloc.errors import SkylocError

GENERATOR_VERSION = 2  # bump when the generator's output changes: cached worlds are then regenerated
DEFAULT_SIZE_PX = (4000, 3000)
DEFAULT_GSD_M = 0.5
DEFAULT_SEED = 7
CRS_WORLD = CRS.from_epsg(32631)
ORIGIN = (498_000.0, 4_986_000.0)  # upper-left corner, UTM 31N metres
SHADOW = np.array([-0.34, -0.94]) / math.tan(math.radians(50))  # image offset (x, y) per metre of height

# crop: relative frequency, colour A, colour B (rows / tramlines), row period range (m), row contrast,
# row sharpness, tramline period range (m), tramline darkening, blotchiness
CROPS = {
    "wheat": (0.20, (196, 170, 108), (150, 130, 80), (0, 0), 0.0, 1, (12, 24), 0.22, 0.10),
    "cereal": (0.15, (108, 138, 62), (80, 110, 50), (0, 0), 0.0, 1, (12, 24), 0.20, 0.12),
    "maize": (0.10, (86, 116, 54), (60, 78, 44), (1.5, 3.0), 0.6, 1, (0, 0), 0.0, 0.08),
    "plough": (0.14, (128, 102, 80), (92, 72, 58), (1.2, 2.5), 0.8, 2, (0, 0), 0.0, 0.10),
    "meadow": (0.18, (102, 136, 66), (84, 116, 56), (0, 0), 0.0, 1, (0, 0), 0.0, 0.14),
    "hay": (0.08, (168, 168, 100), (128, 138, 78), (5, 8), 0.7, 2, (0, 0), 0.0, 0.10),
    "rapeseed": (0.04, (212, 196, 72), (170, 160, 60), (0, 0), 0.0, 1, (14, 24), 0.18, 0.08),
    "vineyard": (0.04, (140, 120, 90), (62, 90, 44), (2.5, 4.0), 1.0, 4, (0, 0), 0.0, 0.06),
    "orchard": (0.03, (118, 140, 76), (100, 124, 66), (0, 0), 0.0, 1, (0, 0), 0.0, 0.15),
    "wood": (0.04, (48, 70, 38), (40, 58, 32), (0, 0), 0.0, 1, (0, 0), 0.0, 0.25),
}


def default_cache_dir() -> Path:
    """Where generated worlds are cached: $SKYLOC_CACHE, else $XDG_CACHE_HOME/skyloc, else ~/.cache/skyloc."""
    if os.environ.get("SKYLOC_CACHE"):
        return Path(os.environ["SKYLOC_CACHE"])
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]) / "skyloc"
    return Path.home() / ".cache" / "skyloc"


def ensure_world(cache_dir: Path | None = None) -> Path:
    """Path to the default world GeoTIFF, generated (a few seconds) on first use and cached.

    The file name carries the generator version and seed, so a new generator regenerates; written to a
    temporary file and renamed, so a concurrent or interrupted run never leaves a half-written world.
    """
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"world-v{GENERATOR_VERSION}-seed{DEFAULT_SEED}.tif"
    if path.is_file():
        return path
    tmp = folder / f".{path.stem}.{os.getpid()}.tmp.tif"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        generate_world(tmp, DEFAULT_SIZE_PX, DEFAULT_GSD_M, DEFAULT_SEED)
        os.replace(tmp, path)
    except (OSError, RasterioError) as e:
        raise SkylocError(f"{folder}: cannot write the generated world there ({e})") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def generate_world(path: Path, size_px: tuple[int, int] = DEFAULT_SIZE_PX, gsd_m: float = DEFAULT_GSD_M,
                   seed: int = DEFAULT_SEED) -> Path:
    """Write a world GeoTIFF (RGB uint8, EPSG:32631, upper-left at ORIGIN) of size_px (width, height) pixels."""
    image = world_image(size_px, gsd_m, seed)
    profile = {"driver": "GTiff", "width": size_px[0], "height": size_px[1], "count": 3, "dtype": "uint8",
               "crs": CRS_WORLD, "transform": Affine(gsd_m, 0.0, ORIGIN[0], 0.0, -gsd_m, ORIGIN[1]),
               "tiled": True, "blockxsize": 512, "blockysize": 512, "compress": "deflate", "zlevel": 1,
               "predictor": 2, "photometric": "RGB"}
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(image.transpose(2, 0, 1))
        ds.update_tags(generator="skyloc.world", generator_version=str(GENERATOR_VERSION), seed=str(seed),
                       note="synthetic imagery: depicts no real place")
    return Path(path)


def world_image(size_px: tuple[int, int] = DEFAULT_SIZE_PX, gsd_m: float = DEFAULT_GSD_M,
                seed: int = DEFAULT_SEED) -> np.ndarray:
    """The world's pixels, (height, width, 3) RGB uint8; same arguments, same pixels."""
    w, h = int(size_px[0]), int(size_px[1])
    if w < 16 or h < 16 or not gsd_m > 0:
        raise SkylocError(f"world: {size_px} px at {gsd_m} m/px is too small (at least 16 × 16 px, gsd > 0)")
    rng = np.random.default_rng(seed)
    px = 1.0 / gsd_m  # pixels per metre
    km2 = w * h * gsd_m**2 / 1e6
    image, labels, kinds, boxes = _fields(rng, w, h, px)
    shadow = np.zeros((h, w), np.float32)
    trees: list[tuple[float, float, float]] = []  # (x px, y px, radius px)
    _river(image, rng, w, h, px, trees)
    for _ in range(max(1, round(0.7 * km2))):
        _road(image, _bezier(_road_across(rng, w, h), 2 * px), px, width_m=rng.uniform(5.5, 7.5),
              colour=(98, 98, 100), verge=(150, 150, 130))
    for _ in range(max(1, round(1.5 * km2))):  # farm tracks: short, unpaved
        _road(image, _bezier(_track(rng, w, h, px), 2 * px), px, width_m=3.0, colour=(158, 142, 112),
              verge=(118, 130, 80))
    _hedges_and_woods(rng, labels, kinds, boxes, px, trees)
    _scatter_trees(rng, w, h, px, km2, trees)
    roofs = _buildings(rng, w, h, px, km2, shadow)
    for x, y, r in trees:  # tree shadows, partly under the crown
        dx, dy = SHADOW * 1.2 * r
        _circle(shadow, x + dx, y + dy, r, 0.55)
    image *= 1.0 - np.minimum(shadow, 0.6)[:, :, None]
    for poly, colour in roofs:
        _poly(image, poly, colour)
    for x, y, r in trees:
        g = rng.uniform(0.75, 1.15)
        _circle(image, x, y, r, (40 * g, 62 * g, 34 * g))
        _circle(image, x + 0.3 * r, y + 0.3 * r, 0.55 * r, (58 * g, 84 * g, 44 * g))
    image *= _fine_texture(rng, w, h, px, km2)[:, :, None]
    grain = _noise(rng, w, h, 1.5 * px) * 6.0
    grain += rng.standard_normal((h, w), np.float32) * 3.0 + 0.5  # + 0.5: round, not truncate, below
    image += grain[:, :, None]
    del grain
    cv2.GaussianBlur(image, (0, 0), 0.6, dst=image)
    np.clip(image, 0, 255, out=image)
    return image.astype(np.uint8)


def _fine_texture(rng: np.random.Generator, w: int, h: int, px: float, km2: float) -> np.ndarray:
    """A multiplicative brightness factor ~1 with the fine detail real ground has at 1–4 m (clumps of crop and
    grass, soil, stones, bushes): without it a field is a smooth ramp that a local-feature detector at 80 m
    finds few corners in, unlike real imagery."""
    factor = 1.0 + _noise(rng, w, h, 3.0 * px) * 0.06 + _noise(rng, w, h, 1.2 * px) * 0.05
    specks = np.zeros((h, w), np.float32)
    n = int(km2 * 60_000)  # ~ one speck every 4 × 4 m
    specks[rng.integers(0, h, n), rng.integers(0, w, n)] = rng.choice([-1.0, 1.0], n) * rng.uniform(0.5, 1.0, n)
    sigma = max(0.5, 0.6 * px)
    specks = cv2.GaussianBlur(specks, (0, 0), sigma) * (2 * math.pi * sigma**2)  # a speck peaks at its value
    factor += np.clip(specks, -1.0, 1.0) * 0.22
    return np.clip(factor, 0.6, 1.4)


def _noise(rng: np.random.Generator, w: int, h: int, scale_px: float) -> np.ndarray:
    """Smooth gaussian-ish noise of std ~1 with features about scale_px pixels across."""
    gw, gh = max(2, int(w / scale_px) + 2), max(2, int(h / scale_px) + 2)
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _circle(image: np.ndarray, x: float, y: float, r: float, value) -> None:
    cv2.circle(image, (int(round(x * 8)), int(round(y * 8))), max(1, int(round(r * 8))), value, -1, cv2.LINE_AA, 3)


def _poly(image: np.ndarray, poly: np.ndarray, value) -> None:
    cv2.fillPoly(image, [np.round(poly * 8).astype(np.int32)], value, cv2.LINE_AA, 3)


def _fields(rng: np.random.Generator, w: int, h: int, px: float) -> tuple[np.ndarray, np.ndarray, list[str], list]:
    """A Voronoi patchwork of fields with wiggly edges, each textured by its crop; grassy margins.

    Returns the image, the field label of each pixel (-1 on field edges), each field's crop and bounding box.
    """
    spacing = 120.0 * px
    gx, gy = np.meshgrid(np.arange(-1, w / spacing + 1), np.arange(-1, h / spacing + 1))
    seeds = (np.stack([gx.ravel(), gy.ravel()], -1) + rng.uniform(0.1, 0.9, (gx.size, 2))) * spacing
    seeds = seeds[rng.random(len(seeds)) > 0.3]  # merging neighbours: fields of varied sizes
    subdiv = cv2.Subdiv2D((int(-3 * spacing), int(-3 * spacing), int(w + 6 * spacing), int(h + 6 * spacing)))
    subdiv.insert([tuple(map(float, p)) for p in seeds])
    facets, _ = subdiv.getVoronoiFacetList([])
    labels = np.zeros((h, w), np.float32)
    for i, facet in enumerate(facets):
        cv2.fillPoly(labels, [np.round(facet).astype(np.int32)], float(i))
    disp = 10.0 * px  # wiggle the straight Voronoi edges by up to ~10 m
    dx, dy = (np.clip(_noise(rng, w, h, 90 * px) * 0.6 + _noise(rng, w, h, 25 * px) * 0.2, -1, 1) for _ in "xy")
    mx = np.arange(w, dtype=np.float32) + disp * dx
    my = np.arange(h, dtype=np.float32)[:, None] + disp * dy
    labels = cv2.remap(labels, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE).astype(np.int32)
    del mx, my, dx, dy

    names = list(CROPS)
    weights = np.array([CROPS[n][0] for n in names])
    kinds = [names[k] for k in rng.choice(len(names), len(facets), p=weights / weights.sum())]
    image = np.zeros((h, w, 3), np.float32)
    blotch_lo, blotch_hi = _noise(rng, w, h, 60 * px), _noise(rng, w, h, 8 * px)
    boxes = []
    for i, facet in enumerate(facets):
        x0, y0, bw, bh = cv2.boundingRect(np.round(facet).astype(np.int32))
        c0, r0 = max(0, int(x0 - disp) - 1), max(0, int(y0 - disp) - 1)
        c1, r1 = min(w, int(x0 + bw + disp) + 2), min(h, int(y0 + bh + disp) + 2)
        boxes.append((r0, r1, c0, c1))
        if c1 <= c0 or r1 <= r0:
            continue
        mask = labels[r0:r1, c0:c1] == i
        if not mask.any():
            continue
        _, col_a, col_b, period, contrast, sharp, tram, tram_dark, blotch = CROPS[kinds[i]]
        jitter = rng.normal(1.0, 0.08) * rng.normal(1.0, 0.04, 3)
        col_a, col_b = (np.array(col_a) * jitter).astype(np.float32), (np.array(col_b) * jitter).astype(np.float32)
        angle = rng.uniform(0, np.pi)
        yy, xx = np.ogrid[r0:r1, c0:c1]
        along = (xx * math.cos(angle) + yy * math.sin(angle)).astype(np.float32) / px  # metres across the rows
        s = np.zeros(mask.shape, np.float32)
        if contrast > 0:
            s = 0.5 + 0.5 * np.sin(along * (2 * np.pi / rng.uniform(*period)))
            s = np.clip((s - 0.5) * sharp + 0.5, 0, 1) * contrast
        patch = col_a + (col_b - col_a) * s[:, :, None]
        shade = 1.0 + blotch * (0.7 * blotch_lo[r0:r1, c0:c1] + 0.5 * blotch_hi[r0:r1, c0:c1])
        if tram_dark > 0:
            tram_period = rng.uniform(*tram)
            tramline = np.mod(along + np.float32(rng.uniform(0, tram_period)), np.float32(tram_period)) < 1.0
            shade = shade * (1.0 - np.float32(tram_dark) * tramline)
        patch *= shade[:, :, None]
        np.copyto(image[r0:r1, c0:c1], patch, where=mask[:, :, None])
    edges = np.zeros((h, w), np.uint8)
    edges[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edges[1:, :] |= labels[1:, :] != labels[:-1, :]
    margin = cv2.dilate(edges, np.ones((max(1, int(1.5 * px)),) * 2, np.uint8)) > 0
    image[margin] = image[margin] * 0.5 + np.array([96.0, 122.0, 64.0]) * 0.5
    return image, np.where(edges > 0, -1, labels), kinds, boxes


def _bezier(p: np.ndarray, step_px: float) -> np.ndarray:
    """A cubic Bézier through control points p (4, 2), sampled every ~step_px pixels."""
    n = max(8, int(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / step_px))
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p[0] + 3 * (1 - t) ** 2 * t * p[1] + 3 * (1 - t) * t**2 * p[2] + t**3 * p[3]


def _road_across(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Control points of a road from one map edge to the opposite one."""
    if rng.random() < 0.5:
        ends = [(-0.05 * w, rng.uniform(0.1, 0.9) * h), (1.05 * w, rng.uniform(0.1, 0.9) * h)]
    else:
        ends = [(rng.uniform(0.1, 0.9) * w, -0.05 * h), (rng.uniform(0.1, 0.9) * w, 1.05 * h)]
    mids = rng.uniform(0.1, 0.9, (2, 2)) * [w, h]
    return np.array([ends[0], mids[0], mids[1], ends[1]])


def _track(rng: np.random.Generator, w: int, h: int, px: float) -> np.ndarray:
    """Control points of a short, gently curved farm track (250-600 m)."""
    a = rng.uniform([0, 0], [w, h])
    angle = rng.uniform(0, 2 * np.pi)
    d = rng.uniform(250, 600) * px * np.array([math.cos(angle), math.sin(angle)])
    side = np.array([-d[1], d[0]])
    return np.array([a, a + d / 3 + side * rng.uniform(-0.3, 0.3), a + 2 * d / 3 + side * rng.uniform(-0.3, 0.3),
                     a + d])


def _road(image: np.ndarray, line: np.ndarray, px: float, width_m: float, colour, verge) -> None:
    """Verge, surface and (on wide roads, sampled every 2 m) a dashed centre line: 4 m dashes every 12 m."""
    line = np.round(line * 8).astype(np.int32)
    cv2.polylines(image, [line], False, verge, max(1, int(round((width_m + 2.5) * px))), cv2.LINE_AA, 3)
    cv2.polylines(image, [line], False, colour, max(1, int(round(width_m * px))), cv2.LINE_AA, 3)
    if width_m > 5:
        for k in range(0, len(line) - 2, 6):
            cv2.polylines(image, [line[k:k + 3]], False, (225, 225, 215), 1, cv2.LINE_AA, 3)


def _river(image, rng, w, h, px, trees) -> None:
    """A meandering river across the map: riparian grass, sandy banks, brown-blue water, trees along it."""
    length = 1.2 * max(w, h)
    s = np.arange(0.0, length, 1.5 * px)
    lateral = sum(rng.uniform(20, 60) * px * np.sin(2 * np.pi * s / (rng.uniform(250, 700) * px) + rng.uniform(0, 7))
                  for _ in range(3))
    width = (rng.uniform(12, 18) + 4 * _smooth1d(rng, len(s))) * px
    angle = rng.uniform(-0.4, 0.4) + (0.0 if w >= h else np.pi / 2)
    u, v = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    start = np.array([w / 2, h / 2]) - u * length / 2 + v * rng.uniform(-0.2, 0.2) * min(w, h)
    centre = start + s[:, None] * u + lateral[:, None] * v
    layers = ((width / 2 + 8 * px, (92, 120, 62)), (width / 2 + 2 * px, (150, 134, 100)),
              (width / 2, (70, 86, 84)), (width / 4, (58, 74, 78)))  # grass, banks, water, deeper channel
    for radius, colour in layers:
        for (x, y), r in zip(centre, radius):
            _circle(image, x, y, r, colour)
    normal = np.gradient(centre, axis=0)
    normal = np.stack([-normal[:, 1], normal[:, 0]], -1) / np.linalg.norm(normal, axis=1, keepdims=True)
    for side in (-1, 1):
        for i in np.nonzero(rng.random(len(s)) < 0.35)[0]:
            d = width[i] / 2 + rng.uniform(3, 8) * px
            x, y = centre[i] + side * d * normal[i]
            trees.append((x, y, rng.uniform(2.5, 5.0) * px))


def _smooth1d(rng: np.random.Generator, n: int) -> np.ndarray:
    small = rng.standard_normal(max(2, n // 150 + 2)).astype(np.float32)
    return np.interp(np.linspace(0, len(small) - 1, n), np.arange(len(small)), small)


def _hedges_and_woods(rng, labels, kinds, boxes, px, trees) -> None:
    """Trees along the edges of some fields (hedgerows), dense trees in woods, grids of trees in orchards."""
    hedged = rng.random(len(kinds) + 1) < 0.4
    ys, xs = np.nonzero(labels < 0)
    if len(ys):
        neighbour = cv2.dilate(labels.astype(np.float32), np.ones((5, 5), np.uint8))[ys, xs].astype(int)
        keep = hedged[np.maximum(neighbour, 0)] & (rng.random(len(ys)) < 1.0 / (3.5 * px))
        for x, y in zip(xs[keep], ys[keep]):
            trees.append((x + rng.normal(0, 0.5 * px), y + rng.normal(0, 0.5 * px), rng.uniform(1.8, 3.5) * px))
    h, w = labels.shape
    for i, kind in enumerate(kinds):
        if kind not in ("wood", "orchard"):
            continue
        r0, r1, c0, c1 = boxes[i]
        rows, cols = np.nonzero(labels[r0:r1, c0:c1] == i)
        if len(rows) == 0:
            continue
        rows, cols = rows + r0, cols + c0
        if kind == "wood":
            n = int(len(rows) / (np.pi * (3.0 * px) ** 2) * 1.3)
            pick = rng.integers(0, len(rows), n)
            for y, x in zip(rows[pick], cols[pick]):
                trees.append((x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5), rng.uniform(2.2, 4.5) * px))
        else:
            step, angle = rng.uniform(6, 9) * px, rng.uniform(0, np.pi)
            u, v = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
            extent = max(rows.max() - rows.min(), cols.max() - cols.min()) + step
            grid = np.arange(-extent, extent, step)
            centre = np.array([cols.mean(), rows.mean()])
            pts = centre + grid[:, None, None] * u + grid[None, :, None] * v
            pts = pts.reshape(-1, 2)
            inside = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < w) & (pts[:, 1] < h)
            pts = pts[inside]
            pts = pts[labels[pts[:, 1].astype(int), pts[:, 0].astype(int)] == i]
            for x, y in pts:
                trees.append((x, y, rng.uniform(1.6, 2.4) * px))


def _scatter_trees(rng, w, h, px, km2, trees) -> None:
    """Isolated trees and small copses."""
    for _ in range(int(60 * km2)):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        for _ in range(int(rng.choice([1, 1, 1, 3, 8]))):
            trees.append((x + rng.normal(0, 6 * px), y + rng.normal(0, 6 * px), rng.uniform(2.0, 5.0) * px))


def _buildings(rng, w, h, px, km2, shadow) -> list[tuple[np.ndarray, tuple[float, float, float]]]:
    """Villages and farmsteads: rectangles with two roof slopes (lit, shaded) or flat roofs, shadows cast."""
    roofs = []
    roof_colours = [(168, 88, 62), (150, 76, 56), (182, 104, 76), (84, 84, 90), (172, 172, 170), (122, 102, 92)]
    clusters = [(60, 120, 30)] * max(1, round(0.7 * km2)) + [(25, 50, 4)] * max(2, round(3 * km2))
    sun = np.array([0.34, 0.94])  # image direction towards the sun
    for radius_m, _, count in clusters:
        cx, cy = rng.uniform(0.05, 0.95) * w, rng.uniform(0.05, 0.95) * h
        base_angle = rng.uniform(0, np.pi)
        for _ in range(int(rng.integers(max(2, count // 2), count + 1))):
            x = cx + rng.normal(0, radius_m / 2) * px
            y = cy + rng.normal(0, radius_m / 2) * px
            length, width = rng.uniform(9, 30) * px, rng.uniform(7, 14) * px
            angle = base_angle + rng.choice([0, np.pi / 2]) + rng.normal(0, 0.08)
            u, v = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
            corners = np.array([[x, y]]) + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ np.stack(
                [u * length / 2, v * width / 2])
            height = rng.uniform(4, 9) * px
            hull = cv2.convexHull(np.concatenate([corners, corners + SHADOW * height]).astype(np.float32))[:, 0]
            _poly(shadow, hull, 0.55)
            colour = np.array(roof_colours[int(rng.integers(len(roof_colours)))]) * rng.normal(1.0, 0.06)
            if rng.random() < 0.2:  # flat roof
                roofs.append((corners, tuple(colour)))
                continue
            mid = (corners[[0, 1]] + corners[[3, 2]]) / 2  # ridge along u
            lit = 1.12 if np.dot(-v, sun) > 0 else 0.82
            roofs.append((np.array([corners[0], corners[1], mid[1], mid[0]]), tuple(colour * lit)))
            roofs.append((np.array([mid[0], mid[1], corners[2], corners[3]]), tuple(colour * (1.94 - lit))))
    return roofs
