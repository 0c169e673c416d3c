"""A prior map from orthophotos or satellite imagery: virtual nadir views rendered at the planned height, each
with its exact camera pose, learnt into sub-maps by place (cells), so a flight is localised from take-off.

Why: skyloc learns places from GPS-tagged frames, so it has nothing over ground not flown yet. A raster of the
area (GeoTIFF, a VRT mosaic of tiles, any CRS) gives views of it before the flight: the simulator's renderer
(`skyloc.sim.render`) draws what a nadir camera at `altitude_m` sees, on a grid of places `spacing_m` apart
(default 40 % of the footprint's shorter side: a query anywhere overlaps some view by at least ~60 %, which
registration needs), at each of `headings_deg`: by default 0° when the map learns every quarter turn
(`descriptor.learn_rotations`), else 0° and 90° (with 0/180 learnt, every quarter turn again), so the CNN
search finds a view under any heading; the local features' registration is rotation invariant. A view that shows
one pixel of nodata, alpha 0 or off the raster is not rendered. Each view's camera is exact (position, attitude,
ground height), so it is stored as the sub-map's camera poses (`refine.pose_*`, flagged `refine.pose_fixed`)
and nothing is fitted. Views go into the map's square cells (`skyloc.submap.cell_of`, about the map's anchor),
one sub-map per cell, through `skyloc.learner.Learner.add_posed`: a second raster (another year) and the frames
of flights learnt later join the same cells, and a query registers to whichever frame of a cell it matches best.
Its settings, the area and the places and headings of the views are `skyloc.sim.priorplan`'s.

Safety: cells are written one at a time by `skyloc.mapstore` (atomic files, the manifest last), so a kill at
any moment leaves a map that opens; running the same raster again resumes (cells holding its views are skipped).
Cells are independent: `workers` processes (or the tasks of a Ray cluster at `ray`) render and describe them in
parallel, and the main process writes them in cell order, so the map is the same however they were computed.

Ground: flat at `ground_alt` (the datum of the flights' altitudes), or a DEM's height under each view's nadir;
a cell's ground plane is the median under its views (the camera model has one plane per sub-map).
"""

from __future__ import annotations

import math
import multiprocessing
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import numpy as np
import rasterio
from rasterio.errors import NotGeoreferencedWarning, RasterioError
from rasterio.warp import transform as warp_transform
from tqdm import tqdm

from skyloc import mapstore
from skyloc.cluster import connected, why
from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.flight import Anchor, Frame
from skyloc.learner import Learner
from skyloc.learnt import LearntFrame
from skyloc.registration import intrinsics, register
from skyloc.sim.priorplan import PriorConfig, check, footprint, headings_for, plan, raster_date, read_area
from skyloc.sim.render import Camera, Pose, load_ortho, render_frame
from skyloc.submap import Cell


@dataclass
class PriorReport:
    map_dir: Path
    raster: Path
    views: int  # rendered and learnt by this run
    cells: int  # written by this run
    skipped_cells: int  # already holding this raster's views (a resumed run)
    places: int  # planned places inside the area
    seconds: float
    spacing_m: float
    covered_km2: float = 0.0  # places given views by this run × spacing²: the ground its views cover


# ---- rendering and describing one cell (in the main process or a worker)

_STATE: dict = {}


def _start(raster: str, config_dict: dict, prior: PriorConfig, anchor: Anchor, describer: Describer | None) -> None:
    config = Config.from_dict(config_dict)
    _STATE.update(ortho=load_ortho(Path(raster)), config=config, prior=prior, anchor=anchor,
                  camera=Camera(prior.image_size[0], prior.image_size[1], prior.fov_deg),
                  describer=describer or _single_threaded(config),
                  registrar=register.make_registrar(config.estimator), dem=_open_dem(prior.dem))


def _single_threaded(config: Config) -> Describer:
    from skyloc.backbones import make_backbone

    d = config.descriptor
    backbone = make_backbone(d.backbone, Path(d.weights) if d.weights else None, d.runtime, d.input_size, threads=1)
    return Describer(backbone, tuple(d.histogram_bins))


def _open_dem(path: Path | None):
    if path is None:
        return None
    try:
        with warnings.catch_warnings():  # a raster without a geotransform is refused below, in one line
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            dem = rasterio.open(path)
    except RasterioError as exc:
        raise SkylocError(f"{path}: cannot read the DEM ({exc})") from None
    if dem.crs is None:
        dem.close()
        raise SkylocError(f"{path}: the DEM has no coordinate reference system (not georeferenced)")
    return dem


def _ground(lat: float, lon: float) -> float:
    dem, prior = _STATE["dem"], _STATE["prior"]
    if dem is None:
        return prior.ground_alt
    x, y = warp_transform("EPSG:4326", dem.crs, [lon], [lat])
    value = next(dem.sample([(x[0], y[0])], masked=True))[0]
    return prior.ground_alt if np.ma.is_masked(value) else float(value)


def _views(task: tuple[Cell, list[np.ndarray], str]) -> tuple[Cell, list[LearntFrame], float]:
    """Render, describe and detect the views of one cell's places: the frames (exact poses) and the ground."""
    cell, places, tag = task
    s = _STATE
    config, prior, anchor = s["config"], s["prior"], s["anchor"]
    rotations = tuple(config.descriptor.learn_rotations)
    headings = headings_for(prior, config)
    keep = config.estimator.refine
    focal = intrinsics.focal_from_fov(prior.fov_deg)
    frames, grounds = [], []
    for e, n in places:
        lat, lon, _ = anchor.to_geodetic(np.array([e, n, 0.0]))
        ground = _ground(float(lat), float(lon))
        for heading in headings:
            image, valid = render_frame(s["ortho"], Pose(float(lat), float(lon), prior.altitude_m, 0.0, 0.0,
                                                         float(heading)), s["camera"])
            if not valid.all():  # never a view of nodata, alpha 0 or off the raster
                continue
            centre = np.array([e, n, ground - anchor.alt + prior.altitude_m])
            name = f"prior/{tag}/{e:+.1f}_{n:+.1f}_{heading:05.1f}"
            frames.append(LearntFrame(name, centre, s["describer"].describe_turned(image, rotations),
                                      s["registrar"].detect(image) if keep else None, focal,
                                      np.array([0.0, 0.0, math.radians(heading)])))
            grounds.append(ground - anchor.alt)
    return cell, frames, float(np.median(grounds)) if grounds else 0.0


def _default_config(prior: PriorConfig) -> Config:
    """A new prior map's config: the defaults, in cells of at least 100 m holding about 4 × 4 places (at 80 m:
    100 m; at 200 m: 280 m; at 1,300 m: 1,800 m), so a cell stays a few footprints wide at any height."""
    config = Config()
    width, height = footprint(prior)
    spacing = prior.spacing_m or 0.4 * min(width, height)
    config.submap.kind, config.submap.cell_m = "cells", max(100.0, 10.0 * round(4 * spacing / 10.0))
    return config


def build_prior(raster: Path, map_dir: Path, prior: PriorConfig, config: Config | None = None,
                describer: Describer | None = None, progress: bool = True) -> PriorReport:
    """Render `raster` into the map `map_dir` (created, or the raster's views added to its cells)."""
    started = time.perf_counter()
    check(prior)
    raster, map_dir = Path(raster), Path(map_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ortho = load_ortho(raster)
    if prior.dem is not None:
        _open_dem(prior.dem).close()  # a DEM that cannot be used fails before the map is touched
    exists = (map_dir / mapstore.MANIFEST).exists()
    if exists:
        config = Config.from_dict(mapstore.read_manifest(map_dir).config, where=str(map_dir / mapstore.MANIFEST))
    config = (config or _default_config(prior)).validate()
    if config.submap.kind != "cells":
        raise SkylocError(f"{map_dir}: a prior map needs sub-maps by place ([submap] kind = \"cells\"), "
                          f"not {config.submap.kind!r}")
    width, height = footprint(prior)
    reach = math.hypot(width, height) / 2
    if reach > 0.5 * max(ortho.valid.shape) * ortho.gsd_m:
        raise SkylocError(f"{raster}: a view at {prior.altitude_m:g} m ({width:.0f} × {height:.0f} m) is larger "
                          f"than the raster ({ortho.valid.shape[1] * ortho.gsd_m:.0f} × "
                          f"{ortho.valid.shape[0] * ortho.gsd_m:.0f} m)")
    area = read_area(prior.area) if prior.area is not None else None
    tag = raster.stem
    with mapstore.locked(map_dir):
        first = Frame(raster, ortho.centre[0], ortho.centre[1], prior.ground_alt)
        given = describer  # sent to the workers; else each builds this one: the same map whatever their number
        describer = describer or _single_threaded(config)
        learner = Learner(map_dir, config, describer, first, "unknown")
        cells, spacing = plan(ortho, learner.anchor, prior, config.submap.cell_m, area)
        done = {tuple(r.cell) for r in learner.manifest.submaps
                if r.cell is not None and any(f.startswith(f"prior/{tag}/") for f in r.frames)}
        todo = [(cell, places, tag) for cell, places in cells.items() if cell not in done]
        entry = {"source": str(raster.resolve()), "prior": True, "date": raster_date(raster),
                 "gsd_m": round(ortho.gsd_m, 4), "crs": ortho.crs.to_string(), "settings": _jsonable(asdict(prior)),
                 "spacing_m": round(spacing, 3), "built_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                 "path_length_m": 0.0, "complete": False}
        unfinished = [e for e in learner.manifest.flights if e.get("prior") and not e.get("complete")
                      and e.get("source") == entry["source"]]
        if unfinished:  # a killed build of this raster resumed: its entry, completed below
            entry = unfinished[-1]
        else:
            learner.manifest.flights.append(entry)  # written with the first cell: a killed build says so
        views, covered = 0, set()
        with _pool(raster, config, prior, learner.anchor, describer, given, len(todo)) as results:
            for cell, frames, ground_z in tqdm(results(todo), total=len(todo), desc="prior", unit="cell",
                                               disable=not progress):
                if frames:
                    learner.add_posed(cell, frames, ground_z)
                    views += len(frames)
                    covered.update(f.name.rsplit("_", 1)[0] for f in frames)
        entry.update(complete=True, views=sum(f.startswith(f"prior/{tag}/") for r in learner.manifest.submaps
                                              for f in r.frames))
        entry["submaps"] = learner.submap_ids()
        mapstore.write_manifest(map_dir, learner.manifest)
        mapstore.open_index(map_dir, learner.manifest.submaps)  # written now: the first opening reads one file
    if not views and not done:
        raise SkylocError(f"{raster}: no view at {prior.altitude_m:g} m fits inside the raster's valid area"
                          + (" and the area" if area is not None else ""))
    return PriorReport(map_dir, raster, views, len(learner.written), len(done), sum(map(len, cells.values())),
                       time.perf_counter() - started, spacing, len(covered) * spacing ** 2 / 1e6)


class _pool:
    """The cells' views, in cell order: computed here, by `workers` processes (each loads the raster once) or in
    the tasks of the Ray cluster at `prior.ray`."""

    def __init__(self, raster: Path, config: Config, prior: PriorConfig, anchor: Anchor, describer: Describer,
                 given: Describer | None, tasks: int) -> None:
        self.args = (str(raster), config.to_dict(), prior, anchor)
        self.workers = min(prior.workers, max(tasks, 1))
        self.describer, self.given = describer, given  # here; for the workers (None: each builds its own)
        self.pool = None
        self.cluster = None

    def __enter__(self):
        if self.args[2].ray is not None:
            self.cluster = connected(self.args[2].ray)
            remote = self.cluster.__enter__().remote(_views_on_ray)
            return lambda tasks: _in_order([remote.remote((*self.args, self.given), task) for task in tasks])
        if self.workers <= 1:
            _start(*self.args, self.describer)
            return lambda tasks: map(_views, tasks)
        self.pool = multiprocessing.get_context("spawn").Pool(self.workers, _start, (*self.args, self.given))
        return lambda tasks: self.pool.imap(_views, tasks)

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.terminate()
        if self.cluster is not None:
            self.cluster.__exit__(*exc)
        _STATE.clear()


def _views_on_ray(args: tuple, task: tuple[Cell, list[np.ndarray], str]) -> tuple[Cell, list[LearntFrame], float]:
    """One cell's views in a Ray task: its worker process loads the raster and the backbone for the first task of a
    build and keeps them for the next ones."""
    if _STATE.get("args") != args:  # (raster, config, prior, anchor, describer or None)
        _start(*args)
        _STATE["args"] = args
    return _views(task)


def _in_order(refs: list) -> Iterator[tuple[Cell, list[LearntFrame], float]]:
    """The Ray tasks' results in cell order (all were submitted: the cluster runs them as it can), each let go of
    once taken."""
    import ray

    queue = deque(refs)
    while queue:
        try:
            yield ray.get(queue.popleft())
        except ray.exceptions.RayError as exc:
            raise SkylocError(f"--ray: a cell's task failed ({why(exc)})") from None


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return str(value) if isinstance(value, Path) else value
