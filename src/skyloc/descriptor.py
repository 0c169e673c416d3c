"""The papers' colour-histogram image descriptor and the distances used to compare descriptors.

The histogram (papers 003, 004) is the cheap sub-map finder: HSV histograms of five regions of a
128x128 frame (four 64x64 quadrants and a 64x64 centre patch), each scaled to 0..255 and
concatenated (5 x 8 x 12 x 3 = 1,440 values), compared with keyframes by the chi-squared distance.
"""

import cv2
import numpy as np

from skyloc.errors import SkylocError

HIST_SIZE = 128
"""Side of the square image the histogram is computed on (the papers' 128x128 input)."""

_HSV_RANGES = [0, 180, 0, 256, 0, 256]  # OpenCV 8-bit HSV: H in [0, 180), S and V in [0, 256)
# (rows, cols) of the five regions, in the papers' order: top-left, top-right, bottom-right,
# bottom-left quadrant, then the centre patch.
_REGIONS = (
    (slice(0, 64), slice(0, 64)),
    (slice(0, 64), slice(64, 128)),
    (slice(64, 128), slice(64, 128)),
    (slice(64, 128), slice(0, 64)),
    (slice(32, 96), slice(32, 96)),
)


def check_rgb(rgb: np.ndarray, where: str = "image") -> None:
    """Raise SkylocError unless `rgb` is an RGB uint8 array of shape (H, W, 3)."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise SkylocError(f"{where}: expected an RGB uint8 array (H, W, 3), got shape {shape} dtype {dtype}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise SkylocError(f"{where}: empty image of shape {rgb.shape}")


def colour_histogram(rgb: np.ndarray, bins: tuple[int, int, int] = (8, 12, 3)) -> np.ndarray:
    """The 5-region HSV histogram of an RGB uint8 image: float32 of 5 * prod(bins) values in 0..255.

    The image is resized to 128x128 unless it already is (bilinear: a colour count needs no anti-aliasing, and
    INTER_AREA at a non-integer ratio costs ~15x more, a quarter of the CNN's own time); each region's 3-D
    histogram (hue-major, flattened) is min-max scaled so that its largest bin is 255.
    """
    check_rgb(rgb)
    if len(bins) != 3 or any(int(b) < 1 for b in bins):
        raise SkylocError(f"histogram bins must be three positive integers, got {bins}")
    if rgb.shape[:2] != (HIST_SIZE, HIST_SIZE):
        rgb = cv2.resize(rgb, (HIST_SIZE, HIST_SIZE), interpolation=cv2.INTER_LINEAR)
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    sizes = [int(b) for b in bins]
    hists = np.stack([
        cv2.calcHist([hsv[rows, cols]], [0, 1, 2], None, sizes, _HSV_RANGES).ravel()
        for rows, cols in _REGIONS
    ])
    lo = hists.min(axis=1, keepdims=True)
    span = hists.max(axis=1, keepdims=True) - lo
    scaled = np.divide((hists - lo) * 255.0, span, out=np.zeros_like(hists), where=span > 0)  # max bin exactly 255
    return scaled.ravel()


def _as_pair(query: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Query as (D,) and refs as (K, D), both float32 (no copy of float32 refs), or SkylocError on a shape mismatch."""
    q = np.asarray(query, dtype=np.float32).ravel()
    r = np.asarray(refs, dtype=np.float32)
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2 or r.shape[1] != q.shape[0]:
        raise SkylocError(f"descriptor sizes differ: query {q.shape[0]}, references {r.shape}")
    return q, r


def chi2_distances(query: np.ndarray, refs: np.ndarray, eps: float = 1e-10, rotations: int = 1) -> np.ndarray:
    """Symmetric chi-squared distance 0.5 * sum((a - b)^2 / (a + b + eps)) from query (D,) to each row of refs (K, D).

    With `rotations` 2 or 4, the least distance over the query turned by 180° (or by each quarter turn): a
    region's colour histogram does not change when the image turns, so turning the image only moves the four
    corner regions round (they are in clockwise order) and leaves the centre. A UAV flying home over its
    outbound track sees the ground turned by 180°; the papers' distance (rotations = 1) then compares the wrong
    corners.
    """
    q, r = _as_pair(query, refs)
    if rotations not in (1, 2, 4):
        raise SkylocError(f"histogram rotations must be 1, 2 or 4, got {rotations}")
    if rotations > 1 and q.size % len(_REGIONS):
        raise SkylocError(f"histogram of {q.size} values is not five regions: it cannot be turned")
    best = None
    blocks = q.reshape(len(_REGIONS), -1) if rotations > 1 else q
    for shift in range(0, 4, 4 // rotations):
        turned = blocks[[(i - shift) % 4 for i in range(4)] + [4]].ravel() if shift else q
        diff = r - turned
        d = 0.5 * np.sum(diff * diff / (r + turned + eps), axis=1)
        best = d if best is None else np.minimum(best, d)
    return best


def normalise(features: np.ndarray) -> np.ndarray:
    """Row-wise L2 normalisation (float32): cosine similarity becomes a dot product, and the SVRs' RBF width
    independent of the backbone's activation scale."""
    features = np.asarray(features, np.float32)
    norms = np.linalg.norm(features, axis=-1, keepdims=True)
    return features / np.maximum(norms, 1e-12)
