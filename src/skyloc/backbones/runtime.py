"""A backbone run: exported once to ONNX, cached in the user's cache directory, and run by onnxruntime (fast on
CPU); where that is not possible it runs in torch. Weights are read as plain tensors (no pickled code) and
checked key by key against the network.
"""

import hashlib
import os
import pickle
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from skyloc.backbones.networks import BackboneSpec
from skyloc.descriptor import check_rgb
from skyloc.errors import SkylocError

Images = list[np.ndarray] | np.ndarray
_EXPORT_VERSION = 1  # bump when the exported graph changes, so stale cache entries are not reused
_OPSET = 17
SPIN_US = 100  # onnxruntime's idle threads busy-wait this long for more work before they sleep (see `cpu_session`)


def cache_dir() -> Path:
    """Where exported models are kept: $SKYLOC_CACHE, else $XDG_CACHE_HOME/skyloc, else ~/.cache/skyloc."""
    if os.environ.get("SKYLOC_CACHE"):
        return Path(os.environ["SKYLOC_CACHE"]).expanduser()
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "skyloc"
    return Path.home() / ".cache" / "skyloc"


def weights_digest(path: Path) -> str:
    """Short sha256 of a weights file's content (about 20 ms per 20 MB), naming its cache entry."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()[:12]


def onnx_cache_path(name: str, weights: Path, input_size: int) -> Path:
    """The cache file of one backbone exported with one weights file at one input size."""
    return cache_dir() / f"{name}-{weights_digest(weights)}-{input_size}px-v{_EXPORT_VERSION}.onnx"


def _first_line(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return (text[0] if text else type(error).__name__)[:200]


def _few(keys: list[str]) -> str:
    return ", ".join(keys[:3]) + (", ..." if len(keys) > 3 else "")


def read_state_dict(path: Path) -> Mapping[str, torch.Tensor]:
    """A state dict from a .pth/.pt file (safe, weights-only load) or a .safetensors file."""
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # torch's weights-only loader refused it: say why, briefly
        detail = _first_line(e.__context__ or e).split(". Please")[0]
        raise SkylocError(f"{path}: cannot read weights: not a plain tensor state dict ({detail})") from None
    except Exception as e:
        raise SkylocError(f"{path}: cannot read weights: {_first_line(e)}") from None
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SkylocError(f"{path}: not a state dict of tensors")
    return state


def load_weights(module: nn.Module, state: Mapping[str, torch.Tensor], path: Path, name: str,
                 ignore: tuple[str, ...]) -> None:
    """Load `state` into `module`, strict on every key except those under `ignore`."""
    expected = module.state_dict()
    needed = {k for k in expected if not k.startswith(ignore) and not k.endswith("num_batches_tracked")}
    missing = sorted(needed - state.keys())
    unexpected = sorted(k for k in state if k not in expected and not k.startswith(ignore))
    wrong = sorted(k for k in state.keys() & expected.keys() if state[k].shape != expected[k].shape)
    problems = [f"{len(keys)} {what} ({_few(keys)})"
                for what, keys in (("missing keys", missing), ("unexpected keys", unexpected),
                                   ("keys of the wrong shape", wrong)) if keys]
    if problems:
        raise SkylocError(f"{path}: not {name} weights: " + "; ".join(problems))
    module.load_state_dict({k: v for k, v in state.items() if k in expected}, strict=False)


def export_onnx(module: nn.Module, path: Path, input_size: int) -> None:
    """Export `module` (NCHW float32 -> pooled features) to ONNX at `path`, written atomically."""
    write_onnx(module, path, torch.zeros(1, 3, input_size, input_size), input_names=["input"],
               output_names=["features"], dynamic_axes={"input": {0: "batch"}, "features": {0: "batch"}})


def write_onnx(module: nn.Module, path: Path, example: torch.Tensor, **names) -> None:
    """Export `module` traced on `example` to ONNX at `path` (torch.onnx.export's `names`: input and output names,
    dynamic axes), written atomically: a cache read by another process never holds half a model."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy exporter's deprecation and constant-folding notes
            torch.onnx.export(module, (example,), tmp, opset_version=_OPSET, dynamo=False, **names)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a cache may be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def cpu_session(path: Path, threads: int):
    """An onnxruntime CPU session on the model at `path`, every graph optimisation on, `threads` intra-op threads.

    The pool's threads busy-wait for work at most SPIN_US: long enough to catch the next operator of a run (not
    spinning at all, a quiet forward pass took 0.9 ms longer), not the frame's registration that follows it (by
    default they spun on: 24-35 ms of CPU in the 50 ms after a forward pass, `benchmarks/bench_pipeline.py`, on the
    cores the registration runs on); the outputs are the same to the bit (docs/benchmarks.md, "Cost")."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.spin_duration_us", str(SPIN_US))
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class CnnBackbone:
    """A CNN global descriptor run by onnxruntime (exported once, cached) or by torch.

    `runtime` is the runtime in use, "onnx" or "torch"; `onnx_path` the cached model, if any.
    """

    def __init__(self, name: str, spec: BackboneSpec, weights: Path, runtime: str = "auto",
                 input_size: int = 224, threads: int | None = None):
        self.name = name
        self.dim = spec.dim
        self.input_size = input_size
        self.weights = weights
        self.onnx_path: Path | None = None
        self._spec = spec
        self._scale = (1.0 / np.array(spec.std)).astype(np.float32)  # (x - mean) / std = x * scale + shift
        self._shift = (-np.array(spec.mean) / np.array(spec.std)).astype(np.float32)
        self._module: nn.Module | None = None
        self._session = None
        self.runtime = self._start(runtime, threads)

    def _torch_module(self) -> nn.Module:
        """The torch network with its weights, built on first use (not needed with a cached ONNX file)."""
        if self._module is None:
            module = self._spec.build(self.input_size)
            load_weights(module, read_state_dict(self.weights), self.weights, self.name, self._spec.ignore_keys)
            self._module = module.eval()
        return self._module

    def _start(self, runtime: str, threads: int | None) -> str:
        if runtime == "torch":
            self._torch_module()
            return "torch"
        try:
            self._session = self._onnx_session(threads)
            return "onnx"
        except SkylocError:
            raise
        except Exception as e:
            if runtime == "onnx":
                raise SkylocError(f"{self.name}: cannot run on onnxruntime: {_first_line(e)}") from None
            warnings.warn(f"skyloc: {self.name} runs in torch (slower): onnxruntime unavailable: {_first_line(e)}",
                          RuntimeWarning, stacklevel=4)
            self._torch_module()
            return "torch"

    def _onnx_session(self, threads: int | None):
        path = onnx_cache_path(self.name, self.weights, self.input_size)
        if not path.is_file():
            export_onnx(self._torch_module(), path, self.input_size)
        session = cpu_session(path, threads or os.cpu_count() or 1)
        self.onnx_path = path
        return session

    def preprocess(self, images: Images) -> np.ndarray:
        """Resize to input_size x input_size (aspect ratio squashed, INTER_AREA), scale per channel, NCHW float32."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        size = self.input_size
        batch = np.empty((len(images), 3, size, size), dtype=np.float32)
        for i, rgb in enumerate(images):
            check_rgb(rgb, f"image {i}")
            if rgb.shape[:2] != (size, size):
                rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
            for c, plane in enumerate(cv2.split(rgb)):  # per plane: contiguous and about 10x faster than HWC maths
                np.multiply(plane, self._scale[c], out=batch[i, c], casting="unsafe")
                batch[i, c] += self._shift[c]
        return batch

    def forward_batch(self, x: np.ndarray) -> np.ndarray:
        """The bare network on a preprocessed NCHW float32 batch: float32 (N, dim) pooled features."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != (3, self.input_size, self.input_size):
            raise SkylocError(f"{self.name}: expected a batch (N, 3, {self.input_size}, {self.input_size}), "
                              f"got {x.shape}")
        if x.shape[0] == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        if self._session is not None:
            return self._session.run(None, {"input": x})[0]
        with torch.inference_mode():
            return self._torch_module()(torch.from_numpy(x)).numpy()

    def describe(self, images: Images) -> np.ndarray:
        """RGB uint8 image(s) -> float32 (N, dim) pooled features (not L2-normalised)."""
        return self.forward_batch(self.preprocess(images))

