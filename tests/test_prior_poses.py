"""A training frame that registered with no neighbour gets a prior pose yawed along the flight direction only where
its neighbours say that direction (a straight run of three frames): a sub-map's frames are consecutive in what was
learnt, and across frames left out or a turn onto the next line its neighbours lie on another line."""

import csv
import math

import numpy as np
import pytest

from skyloc import fallback, mapstore
from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate
from skyloc.hint import Hint
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import camera, packing, posefit, register, tagcheck

from conftest import DATA, ground_texture, need_data, results_arrays, trivial_errors


def test_the_flight_direction_is_known_only_on_a_straight_run():
    """A lawnmower: north along x = 0, a U-turn, south along x = 200. The old rule (centred difference) points
    the lines' last and first frames across the turn; on a straight run they take their line's direction."""
    track = np.array([[0, 0, 0], [0, 30, 0], [0, 60, 0], [200, 60, 0], [200, 30, 0], [200, 0, 0]], float)
    np.testing.assert_allclose(np.degrees(posefit.track_azimuth(track, 30.0)), [0, 0, 0, 180, 180, 180], atol=1e-9)
    assert abs(math.degrees(posefit.track_azimuth(track)[2])) > 45  # the old rule, across the turn
    # a line's last frame, then a straight return: the runs ending and starting at frame 1 disagree: unknown
    back = np.array([[0, 0, 0], [0, 30, 0], [0, 60, 0], [60, 0, 0], [120, -60, 0]], float)
    azimuth = np.degrees(posefit.track_azimuth(back, 30.0))
    assert np.isnan(azimuth[2]) and azimuth[0] == pytest.approx(0.0) and azimuth[3] == pytest.approx(135.0)
    # no straight run anywhere: no direction, so no prior pose
    zigzag = np.array([[0, 0, 0], [30, 30, 0], [60, 0, 0], [90, 30, 0]], float)
    assert np.isnan(posefit.track_azimuth(zigzag, 30.0)).all()
    empty = posefit.fit_poses(np.c_[zigzag[:, :2], np.full(4, 100.0)], {}, np.full((4, 2), [512, 384]),
                             np.full(4, 0.5), np.zeros(4), 0.0)
    poses, prior = posefit.with_priors(empty, 40.0, 0.0, 30.0)
    assert not prior.any() and not np.isfinite(poses.angles).any()


@pytest.fixture(scope="module")
def seneca_split(tmp_path_factory):
    """Seneca's train.csv learnt with the defaults, and test.csv evaluated on it (once for this module)."""
    need_data(DATA / "seneca" / "train.csv")
    folder = tmp_path_factory.mktemp("seneca") / "map"
    describer = make_describer(Config().descriptor)
    learn(read_manifest(DATA / "seneca" / "train.csv"), folder, Config(), describer, progress=False)
    return folder, evaluate(Localiser(folder, describer), read_manifest(DATA / "seneca" / "test.csv"), progress=False)


@pytest.mark.slow
def test_seneca_prior_poses_face_the_aircrafts_course_and_its_split_places_better(seneca_split):
    """Seneca's split (learn train.csv, evaluate test.csv): every prior pose is yawed within 45° of the aircraft's
    course (gps.csv's track) where the old rule yawed 12 of its 125 frames 45–180° off; measured with the rule
    median 5.3 m, p90 25.6 m (the old rule: 5.9 / 28.8 m), against the nearest training frame's 8.5 m."""
    folder, results = seneca_split
    course = {r["file"]: math.radians(float(r["gps_track_deg"]))
              for r in csv.DictReader((DATA / "seneca" / "gps.csv").read_text().splitlines())}
    manifest = mapstore.read_manifest(folder)
    offsets, old_offsets = [], []
    for record in manifest.submaps:
        submap = mapstore.load_submap(folder, record)
        poses = camera.unpack(submap.refine)
        unfitted = ~np.isfinite(poses.angles).all(axis=1) | (poses.angles[:, :2] == 0).all(axis=1)  # level: a prior
        old = posefit.track_azimuth(submap.track)  # the old rule's direction for the same frames
        for k in np.flatnonzero(unfitted):
            truth = course[record.frames[k]]
            old_offsets.append(abs(np.angle(np.exp(1j * (old[k] - truth)))))
            if np.isfinite(poses.angles[k]).all():
                offsets.append(abs(np.angle(np.exp(1j * (poses.angles[k, 2] - truth)))))
    assert len(offsets) >= 10
    assert np.degrees(max(offsets)) < 45.0  # (a prior's yaw is the direction plus the yaw offset fitted earlier)
    assert np.sum(np.degrees(old_offsets) > 45.0) >= 3  # the same frames by the old rule: this can fail

    truth, estimate = results_arrays(results)
    error = np.linalg.norm((estimate - truth)[:, :2], axis=1)
    track = np.concatenate([mapstore.load_submap(folder, r).track for r in manifest.submaps])
    nearest = np.min(np.linalg.norm(truth[:, None, :2] - track[None, :, :2], axis=2), axis=1)
    trivial = trivial_errors(truth[:, :2], track[:, :2])
    assert np.median(error) < 0.8 * np.median(nearest)
    assert np.median(error) < 0.1 * min(np.median(trivial["centre"]), np.median(trivial["first"]))
    assert np.percentile(error, 90) < 27.5  # the old rule: 28.8 m


def test_a_tag_the_sub_map_contradicts_is_flagged_only_where_the_earlier_pass_does_not_vouch_for_it(monkeypatch):
    """Four frames 20 m apart on a line, 0.1 m per pixel; frame 2's tag is 50 m ahead of where its image is. Inside the
    sub-map its registrations contradict its tag, and frame 0's too (its partners' factors rest on frame 2's tag); an
    earlier pass whose tags agree with the images says which is wrong.
    With no earlier pass, or one that agrees with the tag, nothing is flagged."""
    true = np.array([[0, 0, 80], [0, 20, 80], [0, 40, 80], [0, 60, 80]], float)
    tags = true.copy()
    tags[2, 1] += 50.0
    pixels = lambda d: complex(d[0], d[1]) / 0.1  # noqa: E731 (a pixel step is 0.1 m east / north)
    offsets = {(i, j): pixels(true[j] - true[i]) for i in range(4) for j in range(4) if i != j and abs(i - j) <= 2}
    assert tagcheck.contradicted(tags, offsets, 2) and not tagcheck.contradicted(true, offsets, 2)
    assert tagcheck.contradicted(tags, offsets, 0)  # its partners' factors are fitted on frame 2's tag: ambiguous

    class Registrar:  # every pair registers; `relation` below gives the offset the true positions make
        def register(self, a, b):
            return b

    frames = [type("Frame", (), {"size": (800, 600), "inliers": 100, "i": i})() for i in range(4)]
    earlier = true + [3.0, 0.0, 0.0]  # flown the same way 3 m aside, its tags right
    monkeypatch.setattr(tagcheck.register, "relation", lambda r, a, b: (pixels(true[a.i] - earlier[b.i]), 0j, 1 + 0j))
    check = tagcheck.TagCheck(Registrar())
    courses = np.zeros(4)
    assert not check.flag(tags, offsets, frames, courses).any()  # nothing earlier: nothing flagged
    check.remember(earlier, frames, np.full(4, 0.1 + 0j), courses)
    check.history = [2.0] * tagcheck.MIN_HISTORY
    assert check.flag(tags, offsets, frames, courses).tolist() == [False, False, True, False]
    check.history = [60.0] * tagcheck.MIN_HISTORY  # passes whose tags disagree by 60 m vouch for 50 m
    assert not check.flag(tags, offsets, frames, courses).any()
    check.history = [2.0] * tagcheck.MIN_HISTORY
    assert not check.flag(tags, offsets, frames, courses + np.pi).any()  # the earlier pass flown the other way


def test_the_tag_check_reads_back_what_it_no_longer_holds_and_measures_the_same():
    """Five earlier sub-maps of two frames each (ORB keypoints with upright descriptors, 1 m a pixel along a line of
    ground): a check that holds one sub-map's keypoints at a time, reading the others back through the map file's
    packing, measures the same residuals as one that holds them all, and holds none of their upright descriptors."""
    texture = ground_texture(seed=3)
    registrar = register.Registrar(upright=True)
    xs = [0, 60, 120, 180, 240, 300, 360, 420, 480, 540]
    frames = [registrar.detect(texture[:, x:x + 300]) for x in xs]
    track = np.array([[x + 150.0, 0.0, 100.0] for x in xs])
    every, bounded = tagcheck.TagCheck(registrar, capacity=None), tagcheck.TagCheck(registrar, capacity=1)
    for s in range(5):
        part, factors = frames[2 * s:2 * s + 2], np.full(2, 1.0 + 0j)
        packed = packing.pack(part, factors)
        every.remember(track[2 * s:2 * s + 2], part, factors, np.full(2, math.pi / 2))
        bounded.remember(track[2 * s:2 * s + 2], part, factors, np.full(2, math.pi / 2),
                         reload=lambda packed=packed: packing.unpack(packed)[0])
    queries = [(registrar.detect(texture[:, x:x + 300]), np.array([x + 150.0, 0.0, 100.0])) for x in (30, 270, 90)]
    measured = [every.residuals(enu, k, math.pi / 2) for k, enu in queries]
    assert all(len(r) >= 2 for r in measured)  # each registered to earlier frames of two or more sub-maps
    assert [bounded.residuals(enu, k, math.pi / 2) for k, enu in queries] == measured
    assert bounded.reads >= 3 and len(bounded._held) == 1 and every.reads == 0
    assert all(k.upright is None for held in bounded._held.values() for k in held)


def _frame_by_frame(track: np.ndarray) -> np.ndarray:
    """The tag residuals by their definition, one frame at a time (`confidence._tag_residuals` up to main 14f30de)."""
    en = np.asarray(track, float)[:, :2]
    out = []
    for k in range(2, len(en) - 2):
        q = en[[k - 2, k - 1, k + 1, k + 2]]
        steps = np.linalg.norm(np.diff(q, axis=0), axis=1)
        if steps.min() <= 1e-3:
            continue
        u = (q[2] - q[1]) / steps[1]
        s = np.array([-steps[0], 0.0, steps[1], steps[1] + steps[2]])
        s0 = float(np.clip((en[k] - q[1]) @ u, 0.0, steps[1]))
        w = np.array([np.prod([(s0 - s[j]) / (s[i] - s[j]) for j in range(4) if j != i]) for i in range(4)])
        off = en[k] - w @ q
        out.append((u[0] * off[1] - u[1] * off[0]) / math.sqrt(1.0 + float(w @ w)))
    return np.array(out)


def test_the_tag_residuals_at_once_are_the_frame_by_frame_ones():
    """`confidence._tag_residuals` gives the frame-by-frame definition's figures bit for bit: on Seneca's GPS log, on a
    random walk with repeated fixes (frames beside a repeat give none), and on tracks too short for any."""
    from skyloc import confidence
    from skyloc.flight import Anchor, flight_enu

    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(size=(300, 3)) * [10.0, 10.0, 1.0], axis=0)
    walk[50] = walk[49]
    tracks = [walk, walk[:4], walk[:5], np.zeros((0, 3))]
    log = DATA / "seneca" / "gps.csv"
    if log.exists():
        flight = read_manifest(log)
        first = flight.frames[0]
        tracks.append(flight_enu(flight, Anchor(first.lat, first.lon, first.alt)))
    for track in tracks:
        got, want = confidence._tag_residuals(track), _frame_by_frame(track)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert len(confidence._tag_residuals(walk)) < len(walk) - 4


@pytest.mark.slow
def test_seneca_wrong_tags_are_left_unposed_and_the_frame_they_misplaced_is_placed(seneca_split):
    """Seneca's IMG_0554 and IMG_0555 are tagged 25 and 15 m off (against the first pass over the same ground) and
    their sub-map registers them to IMG_0553; the tag check leaves them unposed and IMG_0553 (3 m from the first
    pass) posed. IMG_0480, which they placed 26 m off, is placed 3.8 m off; the split's p90 is 20.4 m (25.6 m
    without the check), median 5.0 m against the nearest training frame's 8.5 m."""
    folder, results = seneca_split
    factor = {}
    for record in mapstore.read_manifest(folder).submaps:
        factors = packing.unpack(mapstore.load_submap(folder, record).refine)[1]
        factor.update(zip(record.frames, factors))
    assert not np.isfinite(factor["IMG_0554.jpg"]) and not np.isfinite(factor["IMG_0555.jpg"])
    assert np.isfinite(factor["IMG_0553.jpg"])
    truth, estimate = results_arrays(results)
    error = dict(zip([r["file"] for r in results["frames"]], np.linalg.norm((estimate - truth)[:, :2], axis=1)))
    assert error["IMG_0480.jpg"] < 10.0  # 26.1 m without the check
    assert np.percentile(list(error.values()), 90) < 23.0  # 25.6 m without the check


@pytest.mark.slow
def test_seneca_unregistered_frames_are_placed_at_their_candidates_median(seneca_split):
    """The frames of Seneca's split no candidate registers (IMG_0460, IMG_0496, IMG_0576) are placed at the median of
    the CNN candidates' tags: 62–83 m off where the searched sub-map's model places them 65–115 m off (mean 73
    against 97 m), and nearer than the track's centre and first frame."""
    folder, results = seneca_split
    truth, estimate = results_arrays(results)
    unregistered = np.array([not r["refined"] for r in results["frames"]])
    assert 1 <= unregistered.sum() <= 6
    error = np.linalg.norm((estimate - truth)[unregistered, :2], axis=1)
    localiser = Localiser(folder)
    localiser.config.estimator.fallback = "model"
    files = {r["file"]: r for r in results["frames"]}
    model = []
    for frame in read_manifest(DATA / "seneca" / "test.csv").frames:
        if frame.path.name in files and not files[frame.path.name]["refined"]:
            e = localiser.localise_file(frame.path, Hint(frame.alt))
            model.append(np.linalg.norm(e.enu[:2] - np.array(files[frame.path.name]["truth"][:2])))
    assert np.mean(error) < 0.85 * np.mean(model)
    track = np.concatenate([mapstore.load_submap(folder, r).track for r in mapstore.read_manifest(folder).submaps])
    trivial = trivial_errors(truth[unregistered, :2], track[:, :2])
    assert np.mean(error) < 0.9 * min(np.mean(trivial["centre"]), np.mean(trivial["first"]))


def test_the_candidates_median_places_a_frame_only_where_the_candidates_agree_on_one_place():
    """Candidates within a footprint of one another: their median; spread over far-apart parts of the map (their
    median on no frame) or the frame itself in the map: the model's placement is kept."""
    from types import SimpleNamespace

    def fake(points, similarity=0.8):
        frames = {0: SimpleNamespace(track=np.column_stack([points, np.zeros(len(points))]),
                                     factors=np.full(len(points), 0.1 + 0j),
                                     keypoints=[SimpleNamespace(size=(500, 400))] * len(points))}  # 50 m wide
        candidates = [SimpleNamespace(submap=0, frame=i, similarity=similarity) for i in range(len(points))]
        return SimpleNamespace(frames=frames, candidates=lambda feature: candidates)

    model = np.array([500.0, 500.0, 80.0])
    near = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0], [5.0, 30.0], [15.0, 10.0]])
    placed = fallback.candidates_median(fake(near), np.zeros(8), model)
    assert np.allclose(placed, [10.0, 5.0, 80.0])
    apart = np.array([[0.0, 0.0], [400.0, 0.0], [0.0, 400.0], [400.0, 400.0], [800.0, 800.0]])
    assert np.allclose(fallback.candidates_median(fake(apart), np.zeros(8), model), model)
    assert np.allclose(fallback.candidates_median(fake(near, similarity=0.995), np.zeros(8), model), model)


@pytest.mark.slow
def test_seneca_img_0460_registers_to_the_track_neighbour_of_its_candidate(seneca_split):
    """IMG_0460's best CNN candidates lie 68–110 m off and none registers; the training frame beside one of them
    along its track, 29 m from it, does (26 inliers with the dense query: 13 with the query's own 500 keypoints):
    it is placed within 10 m, where the candidates' median put it 83 m off, and at half the trivial answers' error or
    less (the track's centre, its first frame, the nearest training frame)."""
    folder, results = seneca_split
    frame = next(r for r in results["frames"] if r["file"] == "IMG_0460.jpg")
    truth, estimate = np.array(frame["truth"][:2]), np.array(frame["estimate"][:2])
    assert frame["refined"]
    assert np.linalg.norm(estimate - truth) < 10.0
    track = np.concatenate([mapstore.load_submap(folder, r).track for r in mapstore.read_manifest(folder).submaps])
    trivial = trivial_errors(truth[None], track[:, :2])
    nearest = np.linalg.norm(track[:, :2] - truth, axis=1).min()  # the nearest training frame's tag: 29 m off
    assert np.linalg.norm(estimate - truth) < 0.5 * min(trivial["centre"][0], trivial["first"][0], nearest)
