
import cv2
import numpy as np
import pytest

from skyloc.descriptor import chi2_distances, colour_histogram, normalise
from skyloc.errors import SkylocError

from conftest import DATA, load_split, need_data

RED = (255, 0, 0)  # HSV (0, 255, 255)
BLUE = (0, 0, 255)  # HSV (120, 255, 255)
GREY = (128, 128, 128)  # HSV (0, 0, 128)


def solid(colour, size=(128, 128)) -> np.ndarray:
    image = np.empty((*size, 3), dtype=np.uint8)
    image[:] = colour
    return image


def bin_of(rgb, bins=(8, 12, 3)) -> int:
    """Flat index (hue-major) of the bin a colour falls in, from OpenCV's HSV of that colour."""
    h, s, v = cv2.cvtColor(np.array([[rgb]], dtype=np.uint8), cv2.COLOR_RGB2HSV)[0, 0].astype(int)
    hb, sb, vb = h * bins[0] // 180, s * bins[1] // 256, v * bins[2] // 256
    return (hb * bins[1] + sb) * bins[2] + vb


def reference(rgb: np.ndarray) -> np.ndarray:
    """The papers' recipe written out plainly with OpenCV."""
    hsv = cv2.cvtColor(cv2.resize(rgb, (128, 128), interpolation=cv2.INTER_LINEAR), cv2.COLOR_RGB2HSV)
    out = []
    for r0, c0 in ((0, 0), (0, 64), (64, 64), (64, 0), (32, 32)):
        hist = cv2.calcHist([hsv[r0:r0 + 64, c0:c0 + 64].copy()], [0, 1, 2], None, [8, 12, 3], [0, 180, 0, 256, 0, 256])
        out.append(cv2.normalize(hist, None, 0, 255, cv2.NORM_MINMAX).ravel())
    return np.concatenate(out)


def test_shape_dtype_range():
    rng = np.random.default_rng(0)
    hist = colour_histogram(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8))
    assert hist.shape == (1440,) and hist.dtype == np.float32
    assert hist.min() == 0.0
    assert np.all(hist.reshape(5, 288).max(axis=1) == 255.0)


def test_matches_plain_opencv_recipe():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (300, 500, 3), dtype=np.uint8)
    np.testing.assert_allclose(colour_histogram(image), reference(image), atol=1e-3)


@pytest.mark.parametrize("colour", [RED, BLUE, GREY, (30, 200, 60)])
def test_solid_colour_fills_one_bin_per_region(colour):
    hist = colour_histogram(solid(colour)).reshape(5, 288)
    expected = np.zeros(288, dtype=np.float32)
    expected[bin_of(colour)] = 255.0
    for region in hist:
        np.testing.assert_array_equal(region, expected)


@pytest.mark.parametrize("region, rows, cols", [
    (0, slice(0, 32), slice(0, 32)),  # top-left corner, outside the centre patch
    (1, slice(0, 32), slice(96, 128)),  # top-right
    (2, slice(96, 128), slice(96, 128)),  # bottom-right
    (3, slice(96, 128), slice(0, 32)),  # bottom-left
])
def test_region_order(region, rows, cols):
    base = solid(GREY)
    marked = base.copy()
    marked[rows, cols] = BLUE
    before = colour_histogram(base).reshape(5, 288)
    after = colour_histogram(marked).reshape(5, 288)
    changed = [i for i in range(5) if not np.array_equal(before[i], after[i])]
    assert changed == [region]
    assert after[region, bin_of(BLUE)] > 0


def test_centre_patch_is_rows_and_cols_32_to_96():
    image = solid(GREY)
    image[32:96, 32:96] = BLUE
    centre = colour_histogram(image).reshape(5, 288)[4]
    assert centre[bin_of(BLUE)] == 255.0 and np.count_nonzero(centre) == 1


def test_larger_image_is_resized_first():
    small = solid(GREY)
    small[0:32, 96:128] = RED
    big = cv2.resize(small, (512, 256), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(colour_histogram(big), colour_histogram(small))
    assert colour_histogram(np.zeros((720, 1280, 3), dtype=np.uint8)).shape == (1440,)


def test_bins_parameter():
    hist = colour_histogram(solid(BLUE), bins=(12, 16, 3))
    assert hist.shape == (5 * 12 * 16 * 3,)
    assert hist.reshape(5, -1)[0, bin_of(BLUE, (12, 16, 3))] == 255.0
    assert colour_histogram(solid(BLUE), bins=(10, 5, 3)).shape == (750,)


@pytest.mark.parametrize("bad", [np.zeros((64, 64), np.uint8), np.zeros((64, 64, 3), np.float32),
                                 np.zeros((64, 64, 4), np.uint8), np.zeros((0, 64, 3), np.uint8)])
def test_bad_images_raise(bad):
    with pytest.raises(SkylocError):
        colour_histogram(bad)


def test_chi2_properties():
    rng = np.random.default_rng(2)
    a, b = (colour_histogram(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)) for _ in range(2))
    refs = np.stack([a, b, np.zeros_like(a)])
    d = chi2_distances(a, refs)
    assert d.shape == (3,)
    assert d[0] == 0.0 and d[1] > 0 and d[2] > 0
    assert chi2_distances(a, b[None])[0] == pytest.approx(chi2_distances(b, a[None])[0])
    loop = [0.5 * sum((x - y) ** 2 / (x + y + 1e-10) for x, y in zip(a.astype(float), r.astype(float))) for r in refs]
    np.testing.assert_allclose(d, loop, rtol=1e-6)  # float32 arithmetic
    assert chi2_distances(np.zeros(4), np.zeros((2, 4))).tolist() == [0.0, 0.0]


def test_normalise_makes_cosine_a_dot_product():
    refs = normalise(np.array([[2.0, 0.0], [0.0, 3.0], [-1.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(refs @ normalise(np.array([1.0, 0.0])), [1.0, 0.0, -1.0, 0.0], atol=1e-7)
    assert refs.dtype == np.float32 and np.all(np.isfinite(refs))


def test_distance_size_mismatch_raises():
    with pytest.raises(SkylocError):
        chi2_distances(np.zeros(3), np.zeros((2, 4)))


@pytest.mark.slow
def test_histogram_finds_nearby_frames_on_seneca():
    """The nearest training frame by chi-squared lies far closer to a test frame than a random one."""
    train, train_xy = load_split(need_data(DATA / "seneca" / "train.csv").parent, "train")
    test, test_xy = load_split(DATA / "seneca", "test")
    refs = np.stack([colour_histogram(f) for f in train])
    nearest = [int(np.argmin(chi2_distances(colour_histogram(f), refs))) for f in test]
    error = np.linalg.norm(test_xy - train_xy[nearest], axis=1)
    chance = np.linalg.norm(test_xy[:, None] - train_xy[None], axis=2)
    assert np.median(error) < 0.3 * np.median(chance)  # measured: 25 m against 168 m


def test_rotation_aware_chi2_finds_a_turned_view():
    """A view turned 180° matches itself under histogram_rotations = 2 (and 4), not under the papers' χ²."""
    rng = np.random.default_rng(1)
    image = np.zeros((128, 128, 3), np.uint8)
    for (rows, cols), colour in zip(((slice(0, 64), slice(0, 64)), (slice(0, 64), slice(64, 128)),
                                     (slice(64, 128), slice(64, 128)), (slice(64, 128), slice(0, 64))),
                                    ((200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30))):
        image[rows, cols] = colour
    image = np.clip(image + rng.integers(0, 20, image.shape), 0, 255).astype(np.uint8)
    h, turned = colour_histogram(image), colour_histogram(np.ascontiguousarray(image[::-1, ::-1]))
    quarter = colour_histogram(np.ascontiguousarray(np.rot90(image, -1)))
    assert chi2_distances(turned, h[None])[0] > 1000
    assert chi2_distances(turned, h[None], rotations=2)[0] < 0.05 * chi2_distances(turned, h[None])[0]
    assert chi2_distances(quarter, h[None], rotations=4)[0] < 0.05 * chi2_distances(quarter, h[None])[0]
    with pytest.raises(SkylocError):
        chi2_distances(h, h[None], rotations=3)
