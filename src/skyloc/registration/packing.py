"""A sub-map's registration data as plain arrays for its file, and back: the training frames' keypoints (a cascade's
second keypoints, ORB's upright descriptors), their pixel → ground factors, and the registrations between its frames.

These are the `refine.*` arrays of a sub-map file (docs/map-format.md; the camera poses beside them are
`skyloc.registration.camera.pack`). Descriptors keep their type (uint8 for ORB and SIFT, float16 for XFeat), and
arrays added by later versions are optional on reading, so maps from before them open as they did.
"""

from __future__ import annotations

import numpy as np

from skyloc.registration.features import Keypoints

def pack(keypoints: list[Keypoints], factors: np.ndarray) -> dict[str, np.ndarray]:
    """A sub-map's keypoints and factors as plain arrays for the map file (a cascade's second keypoints under
    "second_*"; descriptors keep their type: uint8 for ORB and SIFT, float16 for XFeat)."""
    arrays = _pack_sets(keypoints) | {"size": np.array([k.size for k in keypoints], np.int32),
                                      "factors": np.stack([factors.real, factors.imag], axis=1)}
    if keypoints and all(k.second is not None for k in keypoints):
        arrays |= {f"second_{k}": v for k, v in _pack_sets([k.second for k in keypoints]).items()}
    if keypoints and all(k.upright is not None for k in keypoints):  # the same keypoints: their xy not repeated
        arrays["upright_descriptors"] = np.concatenate([k.upright.descriptors.reshape(-1, 32) for k in keypoints])
    return arrays


def _pack_sets(keypoints: list[Keypoints]) -> dict[str, np.ndarray]:
    width = max((k.descriptors.shape[1] for k in keypoints), default=32)
    dtype = keypoints[0].descriptors.dtype if keypoints else np.uint8
    return {"xy": np.concatenate([k.xy for k in keypoints]).astype(np.float32).reshape(-1, 2),
            "descriptors": np.concatenate([k.descriptors.reshape(-1, width) for k in keypoints]).astype(dtype),
            "offsets": np.cumsum([0] + [len(k.xy) for k in keypoints])}


Pairs = dict[tuple[int, int], complex]


def pack_pairs(offsets: Pairs, relations: Pairs) -> dict[str, np.ndarray]:
    """The registrations between a sub-map's frames (see `factorfit.factors_from_pairs`) as plain arrays: a cell
    keeps them so that a refit on a revisit registers only its new frames. One row per registered pair (i, j), j > i."""
    pairs = sorted((i, j) for (j, i) in relations)
    values = np.array([[offsets[i, j], offsets[j, i], relations[j, i]] for i, j in pairs], complex).reshape(-1, 3)
    return {"pairs": np.array(pairs, np.int64).reshape(-1, 2),
            "pair_values": np.concatenate([values.real, values.imag], axis=1)}


def unpack_pairs(arrays: dict[str, np.ndarray]) -> tuple[Pairs, Pairs]:
    """(offsets, relations) as `pack_pairs` took them; empty when the sub-map kept none."""
    offsets: Pairs = {}
    relations: Pairs = {}
    if "pairs" not in arrays:
        return offsets, relations
    values = arrays["pair_values"][:, :3] + 1j * arrays["pair_values"][:, 3:]
    for (i, j), (ij, ji, m) in zip(arrays["pairs"].tolist(), values):
        offsets[i, j], offsets[j, i], relations[j, i] = complex(ij), complex(ji), complex(m)
    return offsets, relations


def unpack(arrays: dict[str, np.ndarray]) -> tuple[list[Keypoints], np.ndarray]:
    """(keypoints, factors) as `pack` stored them; maps from before the cascade have no "second_*" arrays, those
    from before upright ORB descriptors no "upright_descriptors"."""
    keypoints = _unpack_sets(arrays, "")
    if "second_offsets" in arrays:
        for k, second in zip(keypoints, _unpack_sets(arrays, "second_")):
            k.second = second
    if "upright_descriptors" in arrays:
        o, upright = arrays["offsets"], arrays["upright_descriptors"]
        for k, a, b in zip(keypoints, o[:-1], o[1:]):
            k.upright = Keypoints(k.xy, upright[a:b], k.size)
    return keypoints, arrays["factors"][:, 0] + 1j * arrays["factors"][:, 1]


def _unpack_sets(arrays: dict[str, np.ndarray], prefix: str) -> list[Keypoints]:
    o, xy, descriptors = arrays[prefix + "offsets"], arrays[prefix + "xy"], arrays[prefix + "descriptors"]
    return [Keypoints(xy[a:b], descriptors[a:b], (int(w), int(h)))
            for a, b, (w, h) in zip(o[:-1], o[1:], arrays["size"])]
