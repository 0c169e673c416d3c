import numpy as np
import pytest
import torch

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators.bitnet import NetEstimator, absmax_scale, binarise, quantise
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import write_line_flight


def test_binarise_is_sign_of_the_centred_weights():
    w = torch.tensor([[0.9, -0.2], [0.1, 0.4]])  # mean 0.3: centred 0.6, -0.5, -0.2, 0.1
    np.testing.assert_array_equal(binarise(w).numpy(), [[1.0, -1.0], [-1.0, 1.0]])
    assert binarise(torch.tensor([1.0, 3.0, 2.0]))[2] == 1.0  # exactly the mean counts as +1


def test_binarise_gradient_is_straight_through():
    w = torch.tensor([0.9, -0.2, 0.1, 0.4], requires_grad=True)
    g = torch.tensor([1.0, -2.0, 3.0, 0.5])
    (binarise(w) * g).sum().backward()
    np.testing.assert_array_equal(w.grad.numpy(), g.numpy())


def test_absmax_scale_matches_the_formula_by_hand():
    # γ = max|x| = 2, Q_8 = 128: x·128/2 = 32, −64, 16, 128 → the last clipped to 128 − 1e-5
    x = torch.tensor([[0.5, -1.0, 0.25, 2.0]])
    scaled, gamma = absmax_scale(x)
    assert float(gamma) == 2.0
    np.testing.assert_allclose(scaled.numpy(), [[32.0, -64.0, 16.0, 128 - 1e-5]], rtol=0, atol=1e-5)
    scaled, _ = absmax_scale(torch.tensor([[-4.0, 1.0]]), bits=4)  # Q_4 = 8, γ = 4: −8 → −8 + ε, 2
    np.testing.assert_allclose(scaled.numpy(), [[-8 + 1e-5, 2.0]], atol=1e-6)


def test_quantise_rounds_to_8_bit_integers_per_sample():
    x = torch.tensor([[0.3, -1.0, 0.01], [10.0, 5.0, -2.5]])
    q, gamma = quantise(x)
    np.testing.assert_array_equal(gamma.ravel().numpy(), [1.0, 10.0])
    # 0.3·128 = 38.4 → 38, −128 → −127 (8-bit range), 1.28 → 1; 128 → 127, 64, −32
    np.testing.assert_array_equal(q.numpy(), [[38.0, -127.0, 1.0], [127.0, 64.0, -32.0]])


def test_quantise_gradient_is_straight_through_the_scaling():
    x = torch.tensor([[0.5, -1.0, 0.25, 2.0]], requires_grad=True)
    q, gamma = quantise(x)
    q.sum().backward()
    # d(x·Q/γ)/dx = Q/γ (γ held constant) inside the clip; the largest element, at Q > Q − ε, is clipped: 0
    np.testing.assert_allclose(x.grad.numpy(), [[64.0, 64.0, 64.0, 0.0]])


def _samples(n: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frames whose brightness gradient encodes their position: a network can learn it."""
    rng = np.random.default_rng(seed)
    positions = np.column_stack([np.linspace(0, 100, n), np.linspace(0, 20, n), np.zeros(n)])
    ramp = np.linspace(0, 1, 64)
    frames = [np.clip(np.dstack([ramp[None, :] * 255 * (0.2 + 0.8 * i / n)] * 3) + rng.normal(0, 5, (64, 64, 3)),
                      0, 255) for i in range(n)]
    return np.array(frames, np.uint8), positions


@pytest.mark.parametrize("binary", [True, False])
def test_network_learns_positions_and_round_trips_through_arrays(binary):
    thumbnails, positions = _samples()
    estimator = NetEstimator(binary, epochs=60, input_size=32)
    model = estimator.fit(thumbnails, positions)
    error = np.linalg.norm(model.predict(thumbnails) - positions, axis=1).mean()
    centre = np.linalg.norm(positions.mean(0) - positions, axis=1).mean()
    assert error < 0.5 * centre
    again = estimator.load(model.to_arrays())
    np.testing.assert_allclose(again.predict(thumbnails), model.predict(thumbnails), atol=1e-9)
    np.testing.assert_allclose(estimator.fit(thumbnails, positions).predict(thumbnails), model.predict(thumbnails))


def test_bitnet_stores_one_bit_per_convolution_weight():
    thumbnails, positions = _samples()
    sizes = {b: sum(v.nbytes for v in NetEstimator(b, epochs=2, input_size=32).fit(thumbnails, positions)
                    .to_arrays().values()) for b in (True, False)}
    assert sizes[True] * 10 < sizes[False]


def config(kind: str) -> Config:
    c = Config()
    c.estimator.kind, c.search.method = kind, "histogram"
    c.estimator.refine = False  # the estimator alone, not the registration
    c.estimator.epochs, c.estimator.net_input_size = 40, 32
    return c


@pytest.mark.parametrize("kind, share", [("bitnet", 0.3), ("cnn4-single", 0.6)])
def test_learnt_in_flight_and_localises_held_out_frames(tmp_path, describer, kind, share):
    """A 400 m line (training frames every 10 m, test frames half-way): the per-sub-map network is well within a
    sub-map of the truth, the whole-map one (the papers' weaker single baseline) well within the trivial error."""
    train = write_line_flight(tmp_path, [10.0 * i for i in range(40)], "train.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 39, 3)], "test.csv")
    learn(read_manifest(train), tmp_path / "map", config(kind), describer, progress=False)
    manifest = mapstore.read_manifest(tmp_path / "map")
    first = mapstore.load_submap(tmp_path / "map", manifest.submaps[0])
    if kind == "bitnet":
        assert any(k.endswith(".bits") for k in first.model) and first.thumbnails is None
    else:  # the whole-map refit reads the frames' pixels back from the sub-maps
        assert first.thumbnails.shape == (len(first.positions), 128, 128, 3) and manifest.global_model
    results = evaluate(Localiser(tmp_path / "map", describer), read_manifest(test), progress=False)
    truth = np.array([r["truth"] for r in results["frames"]])
    track = np.concatenate([s.track for s in Localiser(tmp_path / "map", describer).submaps])
    centre = np.linalg.norm(truth - track.mean(0), axis=1).mean()
    first_frame = np.linalg.norm(truth - track[0], axis=1).mean()
    assert results["error_m"]["mean"] < share * min(centre, first_frame)
