import importlib.util
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import skyloc.backbones.runtime as bb
from skyloc.backbones import Backbone, make_backbone
from skyloc.backbones.networks import ResNet18Features
from skyloc.descriptor import normalise
from skyloc.errors import SkylocError

from conftest import DATA, load_split, need_data

_MPL = importlib.util.find_spec("matplotlib")
HOPPER = Path(_MPL.origin).parent / "mpl-data" / "sample_data" / "grace_hopper.jpg" if _MPL else Path("missing")
MILITARY_UNIFORM = 652  # ImageNet class index


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh SKYLOC_CACHE for this module, so each session exports exactly once."""
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("cache")
        mp.setenv("SKYLOC_CACHE", str(path))
        yield path


@pytest.fixture(scope="module")
def lite_onnx(cache):
    return make_backbone(runtime="onnx")


@pytest.fixture(scope="module")
def lite_torch(cache):
    return make_backbone(runtime="torch")


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8), (0, 0), 8)
    return [smooth, rng.integers(0, 256, (300, 400, 3), dtype=np.uint8), np.full((224, 224, 3), 90, np.uint8)]


@pytest.fixture(scope="module")
def resnet_state():
    """A randomly initialised ResNet18 state dict in torchvision's key format (fc included)."""
    torch.manual_seed(0)
    state = dict(ResNet18Features().state_dict())
    for k, v in state.items():  # non-trivial batch-norm statistics, so the loaded weights matter
        if k.endswith("running_mean") or k.endswith("running_var"):
            state[k] = torch.rand_like(v) + (0.5 if k.endswith("var") else -0.5)
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    return state


def test_lite0_shape_and_determinism(lite_onnx, frames):
    assert isinstance(lite_onnx, Backbone)
    assert (lite_onnx.name, lite_onnx.dim, lite_onnx.input_size, lite_onnx.runtime) == ("efficientnet-lite0", 1280, 224, "onnx")
    out = lite_onnx.describe(frames)
    assert out.shape == (3, 1280) and out.dtype == np.float32
    np.testing.assert_array_equal(out, lite_onnx.describe(frames))
    np.testing.assert_allclose(lite_onnx.describe(frames[0]), out[:1], atol=1e-5)  # one (H, W, 3) frame
    np.testing.assert_allclose(lite_onnx.describe(np.stack([frames[2]] * 2)), out[[2, 2]], atol=1e-5)
    assert lite_onnx.describe([]).shape == (0, 1280)


def test_onnx_threads_sleep_between_runs(lite_onnx):
    """The runtime's thread pool busy-waits for the next operator only briefly: spinning on after each forward pass,
    it burnt 24-35 ms of CPU in the 50 ms after, on the cores the frame's registration runs on next."""
    try:
        spin_us = lite_onnx._session.get_session_options().get_session_config_entry("session.intra_op.spin_duration_us")
    except RuntimeError:  # not set: the runtime's default, spinning on
        spin_us = None
    assert spin_us == str(bb.SPIN_US) and bb.SPIN_US <= 1000


def test_onnx_matches_torch(lite_onnx, lite_torch, frames):
    assert lite_torch.runtime == "torch"
    a, b = lite_onnx.describe(frames), lite_torch.describe(frames)
    assert np.abs(a - b).max() < 1e-4 * max(1.0, np.abs(b).max())


def test_preprocess(lite_onnx, frames):
    x = lite_onnx.preprocess(frames)
    assert x.shape == (3, 3, 224, 224) and x.dtype == np.float32
    small = cv2.resize(frames[0], (224, 224), interpolation=cv2.INTER_AREA).astype(np.float32)
    np.testing.assert_allclose(x[0], ((small - 127.0) / 128.0).transpose(2, 0, 1), atol=1e-6)
    with pytest.raises(SkylocError):
        lite_onnx.preprocess([np.zeros((10, 10), np.uint8)])
    with pytest.raises(SkylocError):
        lite_onnx.forward_batch(np.zeros((1, 3, 100, 100), np.float32))


@pytest.mark.skipif(not HOPPER.is_file(), reason="matplotlib sample image not installed")
def test_lite0_imagenet_sanity(lite_onnx):
    """The pooled features with the package's own classifier recognise a military uniform."""
    rgb = cv2.cvtColor(cv2.imread(str(HOPPER)), cv2.COLOR_BGR2RGB)
    state = torch.load(lite_onnx.weights, map_location="cpu", weights_only=True)
    logits = lite_onnx.describe(rgb) @ state["_fc.weight"].numpy().T + state["_fc.bias"].numpy()
    assert MILITARY_UNIFORM in np.argsort(logits[0])[-3:]


def test_cache_is_reused(lite_onnx, cache, monkeypatch):
    path = lite_onnx.onnx_path
    assert path.parent == cache and path.is_file()
    assert "efficientnet-lite0" in path.name and "224" in path.name
    mtime = path.stat().st_mtime_ns

    def no_export(*args):
        raise AssertionError("exported again")

    monkeypatch.setattr(bb, "export_onnx", no_export)
    again = make_backbone(runtime="onnx")
    assert again.onnx_path == path and path.stat().st_mtime_ns == mtime
    assert not [p for p in cache.iterdir() if p.suffix == ".tmp"]


def test_failed_export_leaves_no_file(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        Path(args[2]).write_bytes(b"half a model")
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch.onnx, "export", broken)
    with pytest.raises(RuntimeError):
        bb.export_onnx(torch.nn.Identity(), tmp_path / "model.onnx", 32)
    assert list(tmp_path.iterdir()) == []


def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("SKYLOC_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert bb.cache_dir() == tmp_path / "skyloc"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert bb.cache_dir() == Path.home() / ".cache" / "skyloc"


def test_auto_falls_back_to_torch_without_onnxruntime(cache, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    with pytest.warns(RuntimeWarning, match="runs in torch"):
        backbone = make_backbone(runtime="auto")
    assert backbone.runtime == "torch"
    with pytest.raises(SkylocError, match="onnxruntime"):
        make_backbone(runtime="onnx")


def test_resnet18_keys_match_torchvision(resnet_state):
    assert len(resnet_state) == 122  # torchvision's resnet18 state dict, num_batches_tracked included
    for key in ("conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
                "layer2.0.downsample.1.running_mean", "layer4.1.bn2.bias", "fc.weight"):
        assert key in resnet_state


def test_resnet18_from_pth_and_safetensors(resnet_state, tmp_path, monkeypatch, frames):
    monkeypatch.setenv("SKYLOC_CACHE", str(tmp_path / "cache"))
    torch.save(resnet_state, tmp_path / "resnet18.pth")
    save_file(resnet_state, str(tmp_path / "resnet18.safetensors"))
    onnx = make_backbone("resnet18", tmp_path / "resnet18.pth", runtime="onnx")
    plain = make_backbone("resnet18", tmp_path / "resnet18.safetensors", runtime="torch")
    assert (onnx.dim, plain.dim) == (512, 512)
    a, b = onnx.describe(frames), plain.describe(frames)
    assert a.shape == (3, 512) and b.shape == (3, 512)
    assert np.abs(a - b).max() < 1e-4 * max(1.0, np.abs(b).max())
    reference = ResNet18Features().eval()
    reference.load_state_dict({k: v for k, v in resnet_state.items() if not k.startswith("fc.")})
    with torch.inference_mode():
        expected = reference(torch.from_numpy(plain.preprocess(frames))).numpy()
    np.testing.assert_allclose(b, expected, rtol=1e-5, atol=1e-5)


def test_weights_change_the_cache_entry(tmp_path, monkeypatch):
    monkeypatch.setenv("SKYLOC_CACHE", str(tmp_path / "cache"))
    content = os.urandom(3 << 20)
    (tmp_path / "a.pth").write_bytes(content)
    (tmp_path / "b.pth").write_bytes(content[:-1] + bytes([content[-1] ^ 1]))  # same size, last byte differs
    assert bb.onnx_cache_path("resnet18", tmp_path / "a.pth", 224) != bb.onnx_cache_path("resnet18", tmp_path / "b.pth", 224)
    assert bb.onnx_cache_path("resnet18", tmp_path / "a.pth", 224) != bb.onnx_cache_path("resnet18", tmp_path / "a.pth", 256)


def test_resnet18_needs_weights():
    with pytest.raises(SkylocError, match="resnet18 needs --weights PATH"):
        make_backbone("resnet18")


def test_bad_weights_files(resnet_state, tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(SkylocError, match=f"{missing}: weights file not found"):
        make_backbone("resnet18", missing)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(os.urandom(1000))
    with pytest.raises(SkylocError, match="garbage.pth: cannot read weights"):
        make_backbone("resnet18", garbage, runtime="torch")
    not_tensors = tmp_path / "not_tensors.pth"
    torch.save({"conv1.weight": 3}, not_tensors)
    with pytest.raises(SkylocError, match="not a state dict of tensors"):
        make_backbone("resnet18", not_tensors, runtime="torch")
    partial = tmp_path / "partial.safetensors"
    save_file({k: v for k, v in resnet_state.items() if not k.startswith("layer4")}, str(partial))
    with pytest.raises(SkylocError, match=r"partial.safetensors: not resnet18 weights: \d+ missing keys \(layer4"):
        make_backbone("resnet18", partial, runtime="auto")
    wrong_shape = tmp_path / "wrong_shape.pth"
    torch.save({**resnet_state, "conv1.weight": torch.zeros(64, 3, 3, 3)}, wrong_shape)
    with pytest.raises(SkylocError, match="keys of the wrong shape"):
        make_backbone("resnet18", wrong_shape, runtime="torch")
    with pytest.raises(SkylocError, match="not efficientnet-lite0 weights"):
        make_backbone("efficientnet-lite0", tmp_path / "partial.safetensors", runtime="torch")


def test_bad_arguments():
    with pytest.raises(SkylocError, match="unknown backbone"):
        make_backbone("vgg16")
    with pytest.raises(SkylocError, match="unknown runtime"):
        make_backbone(runtime="tensorrt")
    with pytest.raises(SkylocError, match="input size"):
        make_backbone(input_size=8)


@pytest.mark.slow
def test_lite0_finds_nearby_frames_on_seneca(lite_onnx):
    """The nearest training frame by feature cosine lies far closer to a test frame than a random one."""
    train, train_xy = load_split(need_data(DATA / "seneca" / "train.csv").parent, "train")
    test, test_xy = load_split(DATA / "seneca", "test")
    refs = lite_onnx.describe(train)
    nearest = np.argmax(normalise(lite_onnx.describe(test)) @ normalise(refs).T, axis=1)
    error = np.linalg.norm(test_xy - train_xy[nearest], axis=1)
    chance = np.linalg.norm(test_xy[:, None] - train_xy[None], axis=2)
    assert np.median(error) < 0.3 * np.median(chance)  # measured: 26 m against 168 m
