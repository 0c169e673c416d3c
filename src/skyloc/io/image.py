"""Decode any frame file to an RGB uint8 array, fast for the common 8-bit JPEG, and refuse broken files.

OpenCV decodes a truncated JPEG without complaint (the missing rows come out grey), so the file's
bytes are checked for an end marker first. EXIF orientation is ignored on purpose: every frame is
read as the sensor stored it, whatever the format, so features stay comparable across frames.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from skyloc.errors import SkylocError

REDUCE_FACTORS = (1, 2, 4, 8)
_JPEG_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


def image_format(head: bytes) -> str:
    """'jpeg', 'png', 'tiff' or 'other', from a file's first bytes."""
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(_PNG_MAGIC):
        return "png"
    if head[:4] in _TIFF_MAGICS:
        return "tiff"
    return "other"


def jpeg_is_complete(data: bytes) -> bool:
    """True if the JPEG's first scan is followed by an EOI marker (FFD9).

    Entropy-coded data never holds FFD9 (0xFF is stuffed as FF00), so any FFD9 after the first
    start-of-scan ends the main image; trailing padding or appended data (MPF previews, motion
    photos) are then allowed. The EXIF thumbnail's own FFD9 lies before the scan and is not counted.
    """
    sos = first_scan_offset(data)
    return sos >= 0 and data.find(b"\xff\xd9", sos) >= 0


def first_scan_offset(data: bytes) -> int:
    """Offset of the first SOS marker (FFDA), walking the marker segments; -1 if there is none."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return -1
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker == 0xDA:
            return pos
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            pos += 2
            continue
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return -1


def png_is_complete(data: bytes) -> bool:
    """True if the PNG holds its IEND chunk (zero length, then 'IEND')."""
    end = data.rfind(b"IEND")
    return end >= 12 and data[end - 4:end] == b"\x00\x00\x00\x00"


def pick_reduce(width: int, target: int) -> int:
    """Largest factor in {1, 2, 4, 8} that keeps width / factor >= target (1 if the width is already small)."""
    if target < 1:
        raise ValueError(f"target width must be >= 1, got {target}")
    return max(r for r in REDUCE_FACTORS if r == 1 or width / r >= target)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) as stored, read from the header without decoding pixels."""
    path = Path(path)
    if not path.is_file():
        raise SkylocError(f"{path}: a folder, not an image file" if path.is_dir() else f"{path}: no such file")
    if path.stat().st_size == 0:
        raise SkylocError(f"{path}: file is empty (0 bytes)")
    try:
        with Image.open(path) as im:
            return im.size
    except UnidentifiedImageError:
        raise SkylocError(f"{path}: not an image (neither JPEG, PNG, TIFF nor another format Pillow reads)") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise SkylocError(f"{path}: not a readable image ({exc})") from None


def load_image(path: Path, reduce: int = 1) -> np.ndarray:
    """Decode a frame to RGB uint8 (H, W, 3), at 1/reduce of its size (reduce in {1, 2, 4, 8}).

    Greyscale is copied to 3 channels, alpha is composited on black (a TIFF's 4th band is dropped
    instead: it may be NIR, not alpha), 16-bit is shifted down to 8 bits, float and other depths are
    scaled min-max. JPEGs are decoded reduced by libjpeg itself (several times faster than a resize).
    """
    if reduce not in REDUCE_FACTORS:
        raise ValueError(f"reduce must be one of {REDUCE_FACTORS}, got {reduce}")
    path = Path(path)
    if not path.is_file():
        raise SkylocError(f"{path}: a folder, not an image file" if path.is_dir() else f"{path}: no such file")
    data = np.fromfile(path, np.uint8)  # not cv2.imread: works with non-ASCII paths everywhere
    if data.size == 0:
        raise SkylocError(f"{path}: file is empty (0 bytes)")
    raw = data.tobytes()
    kind = image_format(raw[:8])
    if (kind == "jpeg" and not jpeg_is_complete(raw)) or (kind == "png" and not png_is_complete(raw)):
        raise SkylocError(f"{path}: image file is truncated")
    flags = (_JPEG_REDUCED[reduce] if kind == "jpeg" else cv2.IMREAD_UNCHANGED) | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error as exc:
        raise SkylocError(f"{path}: cannot decode image ({str(exc).strip().splitlines()[-1]})") from None
    if img is None:
        raise SkylocError(f"{path}: not an image, or a format/depth OpenCV cannot read")
    if img.size == 0:
        raise SkylocError(f"{path}: image has zero size")
    rgb = _to_rgb8(img, drop_alpha=kind == "tiff")
    if kind != "jpeg" and reduce > 1:
        h, w = rgb.shape[:2]
        rgb = cv2.resize(rgb, (-(-w // reduce), -(-h // reduce)), interpolation=cv2.INTER_AREA)
    return rgb


def _to_rgb8(img: np.ndarray, drop_alpha: bool) -> np.ndarray:
    """OpenCV's BGR/BGRA/grey array of any depth → RGB uint8."""
    if img.ndim == 2:
        img = img[:, :, None]
    img = _to_uint8(img)
    channels = img.shape[2]
    if channels == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if channels == 2:  # grey + alpha
        grey = img[:, :, :1] if drop_alpha else _over_black(img[:, :, :1], img[:, :, 1:])
        return cv2.cvtColor(np.ascontiguousarray(grey), cv2.COLOR_GRAY2RGB)
    bgr = img[:, :, :3]
    if channels == 4 and not drop_alpha:
        bgr = _over_black(bgr, img[:, :, 3:])
    return cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2RGB)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """Any depth → uint8: 8-bit as is, 16-bit shifted, bool ×255, anything else min-max over finite values."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if img.dtype == np.bool_:
        return img.astype(np.uint8) * 255
    values = img.astype(np.float64)
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros(img.shape, np.uint8)
    lo, hi = values[finite].min(), values[finite].max()
    scaled = (values - lo) * (255.0 / (hi - lo)) if hi > lo else np.zeros_like(values)
    return np.clip(np.nan_to_num(scaled), 0, 255).round().astype(np.uint8)


def _over_black(color: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Composite uint8 colour on black with a uint8 alpha channel."""
    return ((color.astype(np.uint16) * alpha + 127) // 255).astype(np.uint8)
