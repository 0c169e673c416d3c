"""sigma_m and outside_map: the PnP covariance, footprints, the filter's weighting, and on real thermal frames."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from skyloc import confidence, mapstore
from skyloc.config import Config, ConfidenceConfig, EstimatorConfig
from skyloc.describe import make_describer
from skyloc.errors import SkylocError
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Estimate, Localiser
from skyloc.registration import camera, intrinsics, offset, register
from skyloc.search import outside
from skyloc.search.outside import Footprints, is_outside, Calibration
from skyloc.search.sequence import FilterConfig, fix_sigma
from skyloc.search.verify import FrameSet, Verified, Verifier

from conftest import DATA

M3T = DATA / "thermal" / "m3t"


def _ground_view(n: int, noise_px: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n ground points (flat, ENU) seen by a level camera 60 m up: pixels with noise, K."""
    K = camera.matrix(intrinsics.focal_from_fov(60.0), (640, 480))
    ground = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-22, 22, n), np.zeros(n)])
    R, centre = camera.rotation(0.0, 0.0, 0.0), np.array([0.0, 0.0, 60.0])
    p = (ground - centre) @ R @ K.T
    return p[:, :2] / p[:, 2:3] + rng.normal(0, noise_px, (n, 2)), ground, K


def test_pose_covariance_shrinks_with_more_and_cleaner_matches():
    rng = np.random.default_rng(0)
    sigmas = {}
    for n, noise in ((20, 1.0), (200, 1.0), (200, 0.2)):
        pose = camera.locate(*_ground_view(n, noise, rng), tilt_rms=math.radians(1.0))
        assert pose is not None and np.linalg.norm(pose.centre[:2]) < 1.0
        sigmas[n, noise] = pose.sigma_en_m
    assert sigmas[20, 1.0] > 1.5 * sigmas[200, 1.0] > 1.5 * sigmas[200, 0.2] > 0


def test_footprints_overlap_and_the_flag():
    prints = Footprints(np.array([[0.0, 0.0], [20.0, 0.0]]), np.array([30.0, 30.0]), np.zeros(2), np.full(2, 0.5))
    assert prints.overlap([10.0, 0.0], 60.0) == 1.0  # radius 30 m at 60 m, between the two
    assert prints.overlap([200.0, 0.0], 60.0) == 0.0
    assert 0.2 < prints.overlap([50.0, 0.0], 60.0) < 0.8
    calibration = Calibration(typical=0.1, worst=0.3, n=10)
    assert is_outside(0.1, 100, 0.0, calibration) and not is_outside(0.9, 100, 0.9, calibration)  # footprint decides
    assert is_outside(0.9, 0, 0.35, calibration) and not is_outside(0.9, 0, 0.2, calibration)  # unregistered: CNN
    assert is_outside(None, 100, 0.35, calibration) and not is_outside(None, 100, 0.2, calibration)  # no poses: CNN
    assert is_outside(0.9, 20, 0.35, calibration) and not is_outside(0.9, 20, 0.2, calibration)  # weak: CNN
    assert not is_outside(0.9, 20, 0.35, calibration, weak=outside.weak_inliers(0.0))  # no false one on its ground
    assert outside.weak_inliers(float("nan")) == outside.WEAK_INLIERS - 1  # unmeasured: twice RANSAC's minimum
    assert outside.weak_inliers(0.0) == register.MIN_INLIERS and outside.weak_inliers(24.0) == 48


def test_apart_pairs_are_drawn_without_an_n_by_n_matrix():
    """The false level's pairs: distinct, apart, of frames with keypoints; all of them on a map with few; seeded."""
    x = np.arange(30) * 10.0
    prints = Footprints(np.column_stack([x, np.zeros(30)]), np.full(30, 12.0), np.zeros(30), np.full(30, 0.5))
    known = np.ones(30, bool)
    known[[3, 17]] = False
    gap = np.abs(x[:, None] - x[None])
    every = {(i, j) for i in range(30) for j in range(i + 1, 30) if gap[i, j] > 24 and known[i] and known[j]}
    few = outside.apart_pairs(prints, known, pairs=10_000)
    assert {tuple(p) for p in few.tolist()} == every and len(few) == len(every)  # fewer than asked: every one
    some = outside.apart_pairs(prints, known, pairs=50)
    assert len(some) == 50 == len({tuple(p) for p in some.tolist()}) and {tuple(p) for p in some.tolist()} <= every
    assert np.array_equal(some, outside.apart_pairs(prints, known, pairs=50))  # seeded: the same pairs each time
    assert not {tuple(p) for p in some.tolist()} <= {(i, j) for i, j in every if j - i <= 10}  # drawn over the map
    assert len(outside.apart_pairs(prints, np.zeros(30, bool))) == 0


def _lines(noise_m: float, rng: np.random.Generator) -> list[np.ndarray]:
    """Two survey lines of 60 frames 8 m apart, flown in opposite directions, their tags with `noise_m` per axis."""
    x = np.arange(60) * 8.0
    out = np.column_stack([x, np.zeros(60), np.full(60, 60.0)])
    back = np.column_stack([x[::-1], np.full(60, 40.0), np.full(60, 60.0)])
    return [t + np.column_stack([rng.normal(0, noise_m, (60, 2)), np.zeros(60)]) for t in (out, back)]


def test_tag_noise_is_zero_on_exact_tags_and_the_noise_on_noisy_ones():
    rng = np.random.default_rng(1)
    assert confidence.tag_noise_m(_lines(0.0, rng)) < 1e-9
    assert 2.0 < confidence.tag_noise_m(_lines(3.0, rng)) < 4.0
    turn = [np.concatenate(_lines(0.0, rng))]  # one track with its U-turn: the turn's frames are outliers
    assert confidence.tag_noise_m(turn) < 1e-9
    assert np.isnan(confidence.tag_noise_m([np.zeros((2, 3))]))
    angle = np.delete(np.arange(40) * 0.1, np.arange(3, 40, 4))  # an arc of 300 m radius, every fourth frame left out
    arc = np.column_stack([300 * np.sin(angle), 300 * np.cos(angle), np.full(len(angle), 200.0)])
    assert confidence.tag_noise_m([arc]) < 0.05  # exact tags at an uneven pace on a curve (the even-pace cubic: 1.1 m)


def _frames(noise_m: float, height_error_m: float, rng: np.random.Generator) -> dict[int, FrameSet]:
    """Sub-maps of `_lines` with fitted cameras whose heights differ from the tags' by `height_error_m` RMS."""
    frames = {}
    for k, track in enumerate(_lines(noise_m, rng)):
        centres = track + np.column_stack([np.zeros((60, 2)), rng.normal(0, height_error_m, 60)])
        poses = camera.Poses(np.zeros((60, 3)), centres, np.ones(60), 0.0, math.radians(1.0))
        frames[k] = FrameSet(np.zeros((60, 4)), [], np.ones(60, complex), track, poses)
    return frames


def test_the_maps_georeferencing_error_and_sigma_follow_its_gps():
    """σ of the same registration is larger on a map learnt with 3 m GPS noise than on an exact one; an exact map
    gives a small floor; "tilt" is the σ before (its own formula on the same terms)."""
    rng = np.random.default_rng(2)

    class Map:
        def __init__(self, frames):
            self.frames = frames

    exact = confidence.map_error(Map(_frames(0.0, 0.05, rng)))
    noisy = confidence.map_error(Map(_frames(3.0, 0.7, rng)))
    assert exact.tag_m < 0.01 and 0.03 < exact.height_m < 0.08 and 2.0 < noisy.tag_m < 4.0
    assert exact.tilt_m == pytest.approx(60.0 * math.tan(math.radians(1.0)), rel=0.01)  # height × tan(tilt)
    c = ConfidenceConfig()
    registration = {"gsd_m": 0.2, "formal_m": 0.1, "spread_m": 1.0, "rival_m": 0.0, "map_m": 1.0, "untilted_m": 0.0}

    def sigma(georef: confidence.MapError, config: ConfidenceConfig = c) -> float:
        return confidence.sigma_m(registration | {"tag_m": georef.tag_m, "georef_m": georef.height_m}, config, True)

    # at least the radial 1-σ of the noise the map measures in its own tags (2.3 m per axis here, of 3 m)
    assert sigma(exact) < 1.0 and sigma(noisy) >= math.sqrt(2.0) * noisy.tag_m > 3.0
    assert sigma(noisy) > 4 * sigma(exact)
    old = ConfidenceConfig(method="tilt")
    assert sigma(exact, old) == sigma(noisy, old) == pytest.approx(math.hypot(4 * 0.2, 4 * 0.1, 0.75, 1.75))


def test_a_height_disagreement_beyond_a_ground_pixel_widens_the_registration():
    """The map's camera heights within one ground pixel of its tags are the fit's resolution: σ is the
    registration's own (formal_k × formal, georef_floor_px pixels' floor); 0.8 m off at 0.2 m pixels (4 pixels, as
    on the real DJI flights) is a camera model that misfits: the formal σ widens by misfit_k × √15 pixels and the
    map's term is georef_k × √(0.8² − 0.2²) m. The σ before (formal 4, no misfit, no resolution, georef 8) is one
    setting away."""
    c = ConfidenceConfig()
    terms = {"gsd_m": 0.2, "formal_m": 0.1, "spread_m": 1.0, "rival_m": 0.0, "map_m": 1.0, "untilted_m": 0.0,
             "tag_m": 0.0}
    floor = c.georef_floor_px * 0.2
    assert confidence.sigma_m(terms | {"georef_m": 0.15}, c, True) == pytest.approx(math.hypot(floor, c.formal_k * 0.1))
    misfit = math.sqrt(0.8 ** 2 - 0.2 ** 2)
    assert confidence.sigma_m(terms | {"georef_m": 0.8}, c, True) == pytest.approx(
        math.hypot(floor, math.hypot(c.formal_k, c.misfit_k * misfit / 0.2) * 0.1, c.georef_k * misfit))
    before = ConfidenceConfig(formal_k=4.0, misfit_k=0.0, georef_k=8.0, georef_resolution_px=0.0, georef_floor_px=1.0)
    assert confidence.sigma_m(terms | {"georef_m": 0.15}, before, True) == pytest.approx(
        math.hypot(0.2, 4 * 0.1, 8 * 0.15))
    with pytest.raises(SkylocError, match="confidence.method"):
        Config(confidence=ConfidenceConfig(method="other")).validate()


def test_a_registration_flagged_outside_the_map_is_as_unsure_as_a_frame_off_the_map():
    """A chance registration (flagged outside_map) keeps no registration's σ of a metre or two: at least the σ of an
    unregistered frame outside the map (the RMS distance of the map's frames, with `outside_footprints` (2.5)
    footprint widths)."""
    c = ConfidenceConfig()
    terms = {"gsd_m": 0.2, "formal_m": 0.1, "spread_m": 1.0, "rival_m": 0.0, "map_m": 1.0, "untilted_m": 0.0,
             "tag_m": 0.0, "georef_m": 0.15}
    registered = confidence.sigma_m(terms, c, True)
    assert registered < 1.0 and confidence.sigma_m(terms, c, True, outside_map=True) == registered  # no map terms
    off = terms | {"candidates_m": 20.0, "footprint_m": 60.0, "map_spread_m": 150.0}
    assert confidence.sigma_m(off, c, True, outside_map=True) == pytest.approx(math.hypot(150.0, 2.5 * 60.0))
    assert confidence.sigma_m(off, c, True) == registered  # not flagged: the registration's own


def test_a_frame_off_the_map_is_a_few_footprints_beyond_it():
    """Off the map the truth lies beyond the map's ground, not on it: an unregistered frame flagged outside_map has
    σ √(the map frames' RMS distance² + (2.5 footprint widths)²), where one footprint (the σ before) put the
    no-common legs' far frames at 18 % (Callas) and 37 % (world) within 1σ (docs/confidence.md); `outside_footprints`
    sets it, and a frame over the map keeps the candidates' rule."""
    off = {"candidates_m": 20.0, "footprint_m": 60.0, "map_spread_m": 100.0}
    assert confidence.sigma_m(off, ConfidenceConfig(), False, True) == pytest.approx(math.hypot(100.0, 150.0))
    assert confidence.sigma_m(off, ConfidenceConfig(outside_footprints=1.0), False, True) == pytest.approx(
        math.hypot(100.0, 60.0))
    assert confidence.sigma_m(off, ConfidenceConfig(), False) == pytest.approx(30.0)  # half a footprint


def test_a_rival_the_registration_explains_is_no_rival():
    """A candidate placing the query more than `verify.AGREE_M` (10 m) from the best is a rival: r × its distance
    joins σ, unless it lies within 3 × the registration's own σ (every other term). At 0.2 m pixels, own σ 0.25 m,
    a rival 12 m away is another place; on NAIP from 1,350 m (4.5 m pixels, own σ 15.7 m) one 40 m away is the same
    ground placed by a weak neighbour, one 55 m away is not (a frame 63 m off: its rival kept it from `fly`). At the
    σ constants those figures were measured with (before the seventh round's refit)."""
    c = ConfidenceConfig(formal_k=1.5, georef_floor_px=1.0)
    terms = {"formal_m": 0.1, "spread_m": 1.0, "map_m": 1.0, "untilted_m": 0.0, "tag_m": 0.0, "georef_m": 0.0}
    low = terms | {"gsd_m": 0.2, "rival_m": 0.8 * 12.0, "rival_distance_m": 12.0}
    assert confidence.sigma_m(low, c, True) == pytest.approx(math.hypot(0.2, 0.15, 9.6))
    own = math.hypot(4.5, 15.0)
    high = terms | {"gsd_m": 4.5, "formal_m": 10.0, "rival_m": 0.8 * 40.0, "rival_distance_m": 40.0}
    assert confidence.sigma_m(high, c, True) == pytest.approx(own)
    assert confidence.sigma_m(high, replace(c, rival_sigmas=0.0), True) == pytest.approx(math.hypot(own, 32.0))
    far = high | {"rival_m": 0.8 * 55.0, "rival_distance_m": 55.0}
    assert confidence.sigma_m(far, c, True) == pytest.approx(math.hypot(own, 44.0))


def _turned_verifier(heading_deg: float, tag_offset: offset.TagOffset | None) -> tuple:
    """A verifier holding one sub-map of one frame whose image "up" points north, with the map's measured
    `tag_offset`, and a registration of a query at `heading_deg` on that frame."""
    verifier = Verifier(register.make_registrar(EstimatorConfig()))
    verifier.frames[0] = FrameSet(np.zeros((1, 1)), [None], np.array([0.2 + 0j]), np.zeros((1, 3)))
    verifier.offset = tag_offset
    return Verified(0, 0, np.zeros(2), heading_deg, 100, 1), verifier


def test_a_query_flown_the_other_way_carries_the_maps_measured_tag_offset():
    """Where the map measured its tags' offset from the images (a camera–GPS lag; Seneca's split: 4.1 m back along
    the flight, 3.4 m to its right), a query registered on a frame flown the other way is placed off by
    |R(ψ_q) b − R(ψ_t) b| = 2 |b| (the estimator does not correct it by default), one flown the same way by
    nothing, one turned 90° by √2 |b|; σ carries it. No measured offset, or one within its noise: no term."""
    b = offset.TagOffset(-4.1, 3.4, 1.0, 28)
    size = math.hypot(-4.1, 3.4)
    for heading, expected in ((180.0, 2 * size), (0.0, 0.0), (90.0, math.sqrt(2) * size)):
        verified, verifier = _turned_verifier(heading, b)
        turn, shift = confidence.turned_offset(verified, verifier)
        assert turn == pytest.approx(heading) and shift == pytest.approx(expected, abs=1e-9)
    c = ConfidenceConfig()
    terms = {"gsd_m": 0.2, "formal_m": 0.1, "spread_m": 1.0, "rival_m": 0.0, "map_m": 1.0, "untilted_m": 0.0,
             "tag_m": 0.0, "georef_m": 0.15}
    assert confidence.sigma_m(terms | {"offset_m": 2 * size}, c, True) == pytest.approx(
        math.hypot(confidence.sigma_m(terms, c, True), 2 * size))
    verified, verifier = _turned_verifier(180.0, offset.TagOffset(-0.5, 0.0, 1.0, 28))  # not significant
    assert math.isnan(confidence.turned_offset(verified, verifier)[1])
    verified, verifier = _turned_verifier(180.0, None)
    assert math.isnan(confidence.turned_offset(verified, verifier)[1])
    verified, verifier = _turned_verifier(180.0, b)
    verifier.correct = True  # corrected by it: what is left is the correction's own σ, doubled
    assert confidence.turned_offset(verified, verifier)[1] == pytest.approx(2.0)


def test_a_map_that_measured_no_tag_offset_gives_a_turned_query_its_prior():
    """A map flown one way cannot measure its tags' offset b (thermal-m2ea: 1.1 s of lag, 5.9 m, seen only when both
    ways are learnt); with `offset_prior_m` set, a query it registered flown the other way carries 2 × the prior, one
    turned 90° √2 ×, one flown the same way nothing. A map that measured an offset (significant or not) carries its
    own instead, and one whose images and tags agree within the fit's resolution (an exact simulated GPS) none."""
    prior = 4.3
    c, off = ConfidenceConfig(offset_prior_m=prior), ConfidenceConfig()
    assert off.offset_prior_m == 0.0  # the default: measured, docs/confidence.md "Seventh round"
    base = {"gsd_m": 0.2, "formal_m": 0.1, "spread_m": 1.0, "rival_m": 0.0, "map_m": 1.0, "untilted_m": 0.0,
            "tag_m": 0.0, "georef_m": 0.6}

    def terms(heading: float, tags: offset.TagOffset | None) -> dict[str, float]:
        verified, verifier = _turned_verifier(heading, tags)
        measured = confidence.registered_terms(verified, verifier, georef=confidence.MapError(0.0, 0.6, float("nan")))
        return base | {k: measured[k] for k in ("turn_deg", "offset_m", "offset_measured")}

    for heading, expected in ((180.0, 2 * prior), (90.0, math.sqrt(2) * prior), (0.0, 0.0)):
        t = terms(heading, None)
        assert t["offset_measured"] == 0.0
        assert confidence.sigma_m(t, c, True) == pytest.approx(math.hypot(confidence.sigma_m(t, off, True), expected))
    measured = terms(180.0, offset.TagOffset(-0.5, 0.0, 1.0, 28))  # measured, not significant
    assert measured["offset_measured"] == 1.0
    assert confidence.sigma_m(measured, c, True) == confidence.sigma_m(measured, off, True)
    exact = terms(180.0, None) | {"georef_m": 0.1}  # within a ground pixel (0.2 m): d = 0
    assert confidence.sigma_m(exact, c, True) == confidence.sigma_m(exact, off, True)
    old = {k: v for k, v in terms(180.0, None).items() if k != "offset_measured"}  # evidence written before
    assert confidence.sigma_m(old, c, True) == pytest.approx(math.hypot(confidence.sigma_m(old, off, True), 2 * prior))


def test_a_query_placed_beside_its_frame_carries_the_frames_lever():
    """The registered frame's ground is placed from its fitted pose; an error of its yaw or height turns or scales
    that ground about the frame's nadir, so a query placed beside its frame is off by more than one under it
    (callas:aside-40m and world:aside-40m, 40 m aside, were 43–54 % within 1σ): σ gains `lever_px` × 2 D / w, D the
    estimate's distance from the frame's tag, w the frame's width in pixels. `lever_px` 0 is the σ before, and a
    map learnt before the term keeps 0."""
    verifier = Verifier(register.make_registrar(EstimatorConfig()))
    keypoints = register.Keypoints(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), (400, 300))
    verifier.frames[0] = FrameSet(np.zeros((1, 1)), [keypoints], np.array([0.2 + 0j]), np.array([[10.0, 20.0, 60.0]]))
    georef = confidence.MapError(0.0, 0.05, float("nan"))
    terms = {d: confidence.registered_terms(Verified(0, 0, np.array([10.0 + d, 20.0]), 0.0, 100, 1), verifier,
                                            georef=georef) for d in (0.0, 40.0)}
    assert terms[0.0]["lever_m"] == 0.0 and terms[40.0]["lever_m"] == pytest.approx(2 * 40.0 / 400)
    c = ConfidenceConfig()
    assert c.lever_px > 0  # the default: fitted leave one flight out, docs/confidence.md "Eighth round"
    near, beside = (confidence.sigma_m(terms[d], c, True) for d in (0.0, 40.0))
    assert beside == pytest.approx(math.hypot(near, c.lever_px * 0.2))
    off = replace(c, lever_px=0.0)
    assert confidence.sigma_m(terms[40.0], off, True) == pytest.approx(near)
    assert mapstore.LEARNT_WITHOUT["confidence"]["lever_px"] == 0.0


def test_the_evidence_counts_the_registered_frames_posed_neighbours():
    """`posed_neighbours`: how many of the registered frame's two neighbours on each side in its sub-map have a fitted
    pose (a frame at its sub-map's end is pinned from one side in the pose fit); 2 at the end, 3 next to it, 4 inside,
    fewer beside an unposed frame, NaN without poses. Evidence for diagnosis: σ does not use it ("Eighth round, second
    part" of docs/confidence.md)."""
    verifier = Verifier(register.make_registrar(EstimatorConfig()))
    n = 7
    keypoints = [register.Keypoints(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), (400, 300))] * n
    track = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.full(n, 60.0)])
    angles = np.zeros((n, 3))
    angles[5] = np.nan  # frame 5 not posed
    poses = camera.Poses(angles, track.copy(), np.full(n, 0.87), 0.0, 0.01)
    verifier.frames[0] = FrameSet(np.zeros((n, 1)), keypoints, np.full(n, 0.2 + 0j), track, poses)
    georef = confidence.MapError(0.0, 0.05, float("nan"))

    def count(i: int) -> float:
        return confidence.registered_terms(Verified(0, i, track[i, :2].copy(), 0.0, 100, 1), verifier,
                                           georef=georef)["posed_neighbours"]

    assert [count(i) for i in (0, 1, 2, 3, 6)] == [2.0, 3.0, 4.0, 3.0, 1.0]
    verifier.frames[0] = FrameSet(np.zeros((n, 1)), keypoints, np.full(n, 0.2 + 0j), track)
    assert math.isnan(count(3))


def test_sequence_filter_weighs_a_fix_by_its_sigma():
    c = FilterConfig()
    fix = Estimate(np.zeros(3), 0.0, 0.0, 0.0, None, 0.0, refined=True, sigma_m=8.0)
    assert fix_sigma(fix, c) == pytest.approx(8.0 / math.sqrt(2))
    fix.sigma_m = float("nan")  # none known: the confidence rule
    assert fix_sigma(fix, c) == c.refined_sigma_m


@pytest.fixture(scope="module")
def m3t(tmp_path_factory) -> Localiser:
    if not (M3T / "train.csv").is_file():
        pytest.skip(f"no shared data at {M3T}")
    folder = tmp_path_factory.mktemp("m3t") / "map"
    describer = make_describer(Config().descriptor)
    learn(read_manifest(M3T / "train.csv"), folder, Config(), describer, progress=False)
    return Localiser(folder, describer)


@pytest.mark.slow
def test_sigma_is_larger_on_few_inliers_than_on_many(m3t):
    frame = read_manifest(M3T / "test.csv").frames[3]
    image = m3t.describer.load(frame.path, m3t.config.estimator.refine_image_px)
    feature = m3t.describer.describe(image).feature
    query = m3t.registrar.detect(image)
    few = register.Keypoints(query.xy[::6], query.descriptors[::6], query.size)  # a sixth of the keypoints
    enough, m3t.verifier.enough = m3t.verifier.enough, 0  # every candidate registered: "many" is the best of them
    try:
        many_v, few_v = m3t.verifier.verify(query, feature), m3t.verifier.verify(few, feature)
    finally:
        m3t.verifier.enough = enough
    assert many_v is not None and few_v is not None and few_v.inliers < many_v.inliers / 2
    sigma = [confidence.sigma_m(confidence.registered_terms(v, m3t.verifier, m3t.typical), m3t.config.confidence,
                                True) for v in (many_v, few_v)]
    assert sigma[1] > 1.2 * sigma[0] > 0


@pytest.mark.slow
def test_a_frame_of_another_flight_is_outside_the_map(m3t):
    assert m3t._weak_inliers() == register.MIN_INLIERS  # m3t's frames 60 m apart never register: no false level
    other = read_manifest(DATA / "thermal" / "m2ea" / "test.csv").frames[0]  # thermal too, half a world away
    own = read_manifest(M3T / "test.csv").frames[5]
    away, home = m3t.localise_file(other.path), m3t.localise_file(own.path)
    assert away.outside_map and not home.outside_map
    assert away.sigma_m > 10 * home.sigma_m


@pytest.mark.slow
def test_sigma_coverage_on_a_real_flight_is_within_a_band(m3t):
    result = evaluate(m3t, read_manifest(M3T / "test.csv"), progress=False)
    coverage = result["sigma_coverage"]
    assert coverage["n"] == result["n"] and 0.6 <= coverage["1"] <= 0.97 and coverage["2"] >= 0.9
    error = np.array([np.hypot(*np.subtract(f["estimate"][:2], f["truth"][:2])) for f in result["frames"]])
    sigma = np.array([f["sigma_m"] for f in result["frames"]])
    assert np.median(sigma) < 3 * np.median(error)  # informative: not covering by being huge
    truth = result["outside_map_truth"]
    assert truth["truly_outside"] == 0 and truth["flagged"] == 0  # out and back over the same ground


@pytest.fixture(scope="module")
def callas_maps(tmp_path_factory):
    """The Callas orthophoto flown out and back (20 m/s), the out leg learnt twice: with its exact GPS, and with
    3 m of GPS noise (east and north); the exact way back to localise."""
    ortho = DATA / "ortho" / "callas.tif"
    if not ortho.is_file():
        pytest.skip(f"no orthophoto at {ortho}")
    from skyloc.sim.simulate import SimConfig, simulate

    folder = tmp_path_factory.mktemp("callas-gps")
    describer = make_describer(Config().descriptor)
    maps = {}
    for name, noise in (("exact", 0.0), ("noisy", 3.0)):
        simulate(ortho, folder / name, SimConfig(speed_mps=20.0, gps_noise_m=(noise, noise, 0.0)), progress=False)
        learn(read_manifest(folder / name / "out.csv"), folder / f"map-{name}", Config(), describer, progress=False)
        maps[name] = Localiser(folder / f"map-{name}", describer)
    return maps, read_manifest(folder / "exact" / "back.csv")


@pytest.mark.slow
def test_sigma_follows_the_maps_gps_and_covers_a_simulated_flight(callas_maps):
    maps, back = callas_maps
    assert maps["exact"].map_error.tag_m < 0.1 and 2.0 < maps["noisy"].map_error.tag_m < 4.5
    results = {name: evaluate(m, back, progress=False) for name, m in maps.items()}
    sigma = {name: np.median([f["sigma_m"] for f in r["frames"] if f["refined"]]) for name, r in results.items()}
    error = {name: np.median([np.hypot(*np.subtract(f["estimate"][:2], f["truth"][:2])) for f in r["frames"]])
             for name, r in results.items()}
    assert sigma["exact"] < 0.5 * sigma["noisy"]
    exact, noisy = results["exact"]["sigma_coverage"], results["noisy"]["sigma_coverage"]
    assert 0.6 <= exact["1"] <= 0.9 and exact["2"] >= 0.9 and sigma["exact"] < 1.0  # 79 %, 100 %; 0.49 m (errors
    # 0.29 m); with the formal σ × 4 of before: 1.7 m, 100 %
    assert noisy["1"] >= 0.6 and noisy["2"] >= 0.9 and sigma["noisy"] < 3 * error["noisy"]  # 82 %, 100 %; 8.5 m, 4.7 m
