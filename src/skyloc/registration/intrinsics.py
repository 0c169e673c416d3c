"""A frame's focal length (intrinsics), in image widths, from the first that says it: config, manifest, EXIF, default.

The config's `camera_fov_deg`, else a manifest's `fov_deg` column (the simulator writes it), else EXIF (focal length
over a known sensor width, the focal plane resolution, or the 35 mm equivalent), else `DEFAULT_FOV_DEG`. Horizontal
focal length over image width, so one number fits any decoded size (`skyloc.registration.camera.matrix` makes K of
it). A wrong focal length moves the placement little: the fitted ground height takes up the scale (h / f is what the
GPS baselines fix) and a tilt is fitted in pixels, so h·tan θ stays about what the images show (measured with 60°
instead of EXIF's: Seneca, 71°, median 8.9 → 9.3 m; Brighton, 81°, 1.6 → 1.8 m). With EXIF's focal length
Brighton's fitted height above ground is 39.4 m, DJI's RelativeAltitude 40 m.
"""

from __future__ import annotations

import math
from pathlib import Path

import exifread

DEFAULT_FOV_DEG = 60.0  # horizontal, when nothing says (see the module docstring: placement depends on it little)
# Sensor widths (mm) of the cameras in ../shared/data (1/2.3" sensors), by EXIF model
SENSOR_WIDTH_MM = {"canon powershot elph 300 hs": 6.17, "fc300s": 6.17}


def focal_from_fov(fov_deg: float) -> float:
    """Focal length in image widths of a horizontal field of view."""
    return 0.5 / math.tan(math.radians(fov_deg) / 2.0)


def focal_from_exif(path: Path) -> float | None:
    """Focal length in image widths from a frame's EXIF, or None: focal length over the sensor width (the table
    above, else the focal plane resolution), else the 35 mm equivalent over 36 mm. Assumes the stored image
    spans the sensor's width (a resized, not a cropped, frame)."""
    try:
        with open(path, "rb") as fh:
            tags = exifread.process_file(fh, details=False, extract_thumbnail=False)
    except Exception:  # exifread raises assorted errors on odd files; the frame simply has no intrinsics
        return None
    focal_mm = _ratio(tags.get("EXIF FocalLength"))
    model = str(tags.get("Image Model", "")).strip().lower()
    if focal_mm and model in SENSOR_WIDTH_MM:
        return focal_mm / SENSOR_WIDTH_MM[model]
    resolution, width = _ratio(tags.get("EXIF FocalPlaneXResolution")), _ratio(tags.get("EXIF ExifImageWidth"))
    unit = {2: 25.4, 3: 10.0, 4: 1.0}.get(int(_ratio(tags.get("EXIF FocalPlaneResolutionUnit")) or 2))
    if focal_mm and resolution and width and unit:
        return focal_mm * resolution / unit / width
    equivalent = _ratio(tags.get("EXIF FocalLengthIn35mmFilm"))
    return equivalent / 36.0 if equivalent else None


def _ratio(tag) -> float | None:
    """An exifread value (Ratio or int) as a positive float, or None."""
    if tag is None or not getattr(tag, "values", None):
        return None
    value = tag.values[0]
    try:
        number = float(value.num) / float(value.den) if hasattr(value, "den") else float(value)
    except (ZeroDivisionError, TypeError, ValueError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def focal_for(path: Path | None, fov_deg: float | None, config_fov_deg: float) -> float:
    """A frame's focal length in image widths, from the first that is known: config, manifest, EXIF, default."""
    if config_fov_deg > 0:
        return focal_from_fov(config_fov_deg)
    if fov_deg:
        return focal_from_fov(fov_deg)
    from_exif = focal_from_exif(path) if path is not None else None
    return from_exif if from_exif is not None else focal_from_fov(DEFAULT_FOV_DEG)
