"""load_image on every kind of pixel file a flight may hold, and on broken ones."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from skyloc.errors import SkylocError
from skyloc.io.image import image_size, load_image, pick_reduce

from conftest import DATA, need_data


def _colour_image(h: int = 48, w: int = 64) -> np.ndarray:
    """RGB test pattern: red left half, blue right half, a gradient in green."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2, 0] = 200
    rgb[:, w // 2 :, 2] = 200
    rgb[:, :, 1] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    return rgb


def _write_jpeg(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return path


def test_jpeg_is_rgb(tmp_path):
    rgb = _colour_image()
    img = load_image(_write_jpeg(tmp_path / "a.jpg", rgb))
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert np.abs(img.astype(int) - rgb).mean() < 3  # RGB order, not BGR


def test_greyscale_becomes_three_channels(tmp_path):
    grey = np.tile(np.arange(64, dtype=np.uint8) * 4, (16, 1))
    for name in ("g.png", "g.jpg"):
        cv2.imwrite(str(tmp_path / name), grey)
        img = load_image(tmp_path / name)
        assert img.shape == (16, 64, 3)
        assert (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all()
    assert (load_image(tmp_path / "g.png")[..., 0] == grey).all()


def test_rgba_png_composited_on_black(tmp_path):
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., :3] = (10, 20, 30)
    rgba[:4, :, 3] = 255  # top opaque, bottom transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    img = load_image(tmp_path / "a.png")
    assert img.shape == (8, 8, 3)
    assert (img[:4] == (10, 20, 30)).all() and (img[4:] == 0).all()


def test_grey_alpha_and_palette_png(tmp_path):
    la = np.zeros((4, 4, 2), np.uint8)
    la[..., 0], la[..., 1] = 100, 255
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    assert (load_image(tmp_path / "la.png") == 100).all()
    pal = Image.fromarray(_colour_image(8, 8)).convert("P", palette=Image.Palette.ADAPTIVE, colors=4)
    pal.save(tmp_path / "p.png")
    expected = np.asarray(pal.convert("RGB"))
    assert (load_image(tmp_path / "p.png") == expected).all()


def test_16_bit_png_scaled_to_8_bit(tmp_path):
    deep = np.zeros((4, 4, 3), np.uint16)
    deep[0] = 65535
    deep[1] = 100 * 256 + 7
    cv2.imwrite(str(tmp_path / "d.png"), deep)
    img = load_image(tmp_path / "d.png")
    assert img.dtype == np.uint8
    assert (img[0] == 255).all() and (img[1] == 100).all() and (img[2] == 0).all()


def test_float_tiff_min_max_and_four_band_tiff(tmp_path):
    values = np.linspace(-1.0, 3.0, 16, dtype=np.float32).reshape(4, 4)
    cv2.imwrite(str(tmp_path / "f.tif"), values)
    img = load_image(tmp_path / "f.tif")
    assert img[0, 0, 0] == 0 and img[3, 3, 0] == 255
    bands = np.full((4, 4, 4), 50, np.uint8)
    bands[..., 3] = 0  # e.g. NIR, not alpha: must not blank the image
    cv2.imwrite(str(tmp_path / "b.tif"), bands)
    assert (load_image(tmp_path / "b.tif") == 50).all()


def test_reduce_factors(tmp_path):
    jpg = _write_jpeg(tmp_path / "r.jpg", _colour_image(48, 64))
    Image.fromarray(_colour_image(48, 64)).save(tmp_path / "r.png")
    for reduce in (1, 2, 4, 8):
        for path in (jpg, tmp_path / "r.png"):
            assert load_image(path, reduce).shape == (48 // reduce, 64 // reduce, 3)
    small = load_image(tmp_path / "r.png", 4)
    assert abs(int(small[0, 0, 0]) - 200) < 3  # area-averaged, colours kept
    with pytest.raises(ValueError):
        load_image(jpg, 3)


def test_pick_reduce():
    assert pick_reduce(1024, 224) == 4
    assert pick_reduce(448, 224) == 2
    assert pick_reduce(447, 224) == 1
    assert pick_reduce(100, 224) == 1
    assert pick_reduce(4000, 224) == 8


def test_image_size(tmp_path):
    _write_jpeg(tmp_path / "s.jpg", _colour_image(30, 50))
    assert image_size(tmp_path / "s.jpg") == (50, 30)
    (tmp_path / "x.jpg").write_text("not an image")
    with pytest.raises(SkylocError, match="x.jpg"):
        image_size(tmp_path / "x.jpg")


def test_truncated_jpeg_and_png_rejected(tmp_path):
    data = _write_jpeg(tmp_path / "t.jpg", _colour_image()).read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(SkylocError, match=r"cut\.jpg: image file is truncated"):
        load_image(tmp_path / "cut.jpg")
    cv2.imwrite(str(tmp_path / "t.png"), _colour_image())
    png = (tmp_path / "t.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(png[:-20])
    with pytest.raises(SkylocError, match=r"cut\.png: image file is truncated"):
        load_image(tmp_path / "cut.png")


def test_jpeg_with_trailing_bytes_loads(tmp_path):
    data = _write_jpeg(tmp_path / "t.jpg", _colour_image()).read_bytes()
    (tmp_path / "pad.jpg").write_bytes(data + b"\x00" * 100 + b"appended trailer")
    assert load_image(tmp_path / "pad.jpg").shape == (48, 64, 3)


def test_bad_files(tmp_path):
    with pytest.raises(SkylocError, match=r"missing\.jpg: no such file"):
        load_image(tmp_path / "missing.jpg")
    (tmp_path / "text.jpg").write_text("hello, not pixels")
    with pytest.raises(SkylocError, match=r"text\.jpg: not an image"):
        load_image(tmp_path / "text.jpg")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(SkylocError, match=r"empty\.png: file is empty"):
        load_image(tmp_path / "empty.png")
    with pytest.raises(SkylocError, match="a folder, not an image file"):
        load_image(tmp_path)


def test_non_ascii_path(tmp_path):
    folder = tmp_path / "vol_été_飞行"
    folder.mkdir()
    path = _write_jpeg(folder / "vue_ß.jpg", _colour_image())
    assert load_image(path, 2).shape == (24, 32, 3)


@pytest.mark.slow
def test_shared_jpegs_load_reduced():
    """Real JPEGs decode at a quarter scale (their speed is for benchmarks/, not for a timed test on a busy machine)."""
    files = sorted((DATA / "seneca" / "images").glob("*.jpg"))[:20]
    if not files:
        need_data(DATA / "seneca" / "images" / "*.jpg")
    for path in files:
        img = load_image(path, 4)
        assert img.shape == (192, 256, 3) and img.dtype == np.uint8
        full = cv2.resize(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), (256, 192),
                          interpolation=cv2.INTER_AREA)
        assert np.abs(img.astype(int) - full).mean() < 3  # the same picture (measured ≤ 0.46 grey levels)
    assert image_size(files[0]) == (1024, 768)
