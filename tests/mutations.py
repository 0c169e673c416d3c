"""Break the method on purpose and list the tests that notice, by an assertion.

    PYTHONPATH=$PWD/src .venv/bin/python tests/mutations.py [BREAK ...]          # default: every break
    PYTHONPATH=$PWD/src .venv/bin/python tests/mutations.py --fast [BREAK ...]       # only their fast tests
    PYTHONPATH=$PWD/src .venv/bin/python tests/mutations.py --all-tests [BREAK ...]  # the whole suite per break

Each break wraps one piece of the method (`*args, **kwargs`, so it takes whatever the real one takes) and is
applied in every Python process of the run (pytest itself, the `skyloc` commands the tests start and the Ray
workers, whose PYTHONPATH extends the one given) through a `sitecustomize` put first on PYTHONPATH. Per break the
runner runs the tests named in it (those that can catch it; fast and slow alike, `--fast`: the fast ones only,
a minute or two in all), or with `--all-tests` the whole suite (`-m "slow or not slow"`: about 10 minutes a break
on 2 cores), once unbroken and once broken, and prints
which tests failed on an assertion (`assert`, `pytest.fail`, numpy's `assert_*`) and, apart, which raised another
exception. Only an assertion counts as caught: a break that only crashes tests or that no test notices is a hole.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

ENV = "SKYLOC_MUTATION"
REPORT_ENV = "SKYLOC_MUTATION_REPORT"
TESTS = Path(__file__).resolve().parent
SITE = f"""import os, sys
if os.environ.get({ENV!r}, "none") != "none":
    sys.path.insert(0, {str(TESTS)!r})
    import mutations
    mutations.apply(os.environ[{ENV!r}])
"""
PLUGIN = f"""import json, os
import pytest

OUTCOMES = {{}}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    report = (yield).get_result()
    if report.failed:
        asserted = call.when == "call" and call.excinfo is not None and call.excinfo.errisinstance(
            (AssertionError, pytest.fail.Exception))
        kind = "assertion" if asserted else f"error: {{call.when}} {{call.excinfo.typename if call.excinfo else '?'}}"
        OUTCOMES.setdefault(item.nodeid, kind)
    elif report.skipped:
        OUTCOMES.setdefault(item.nodeid, "skipped")
    elif call.when == "call":
        OUTCOMES.setdefault(item.nodeid, "passed")


def pytest_sessionfinish(session):
    with open(os.environ[{REPORT_ENV!r}], "w") as f:
        json.dump(OUTCOMES, f)
"""

# tests that can catch a break of the estimated position (fast ones first; the slow ones run on ../shared/data)
POSITION = ["tests/test_verify.py::test_return_leg_aside_and_turned_gets_position_and_heading",
            "tests/test_live.py::test_fly_learns_out_and_localises_home_better_than_trivial_answers",
            "tests/test_search_ranges.py::test_ranges_find_the_sub_map_far_better_than_chance",
            "tests/test_search_hierarchical.py::test_hierarchical_beats_the_trivial_answer_and_reports_timing"]


@dataclass
class Break:
    what: str
    tests: list[str]  # pytest node ids (or files) that can catch it


BREAKS = {
    "centre": Break("every estimate is the centre of the map's training track", POSITION),
    "first": Break("every estimate is the map's first training frame", POSITION),
    "swap": Break("east and north swapped", POSITION),
    "offset": Break("every estimate 10 m east of the method's", POSITION),
    "random-submap": Break("every sub-map search returns a random sub-map",
                           ["tests/test_search_ranges.py", "tests/test_search_hierarchical.py",
                            "tests/test_sequence.py::test_localise_follows_the_search_weighing"]),
    "svr-nearest": Break("each SVR replaced by the position of its most similar training frame",
                         ["tests/test_real_data.py::test_svr_places_test_frames_between_training_frames",
                          "tests/test_real_data.py::test_svr_beats_the_nearest_frame_on_brighton"]),
    "verify-offset": Break("the verifier's placement 7 m east of what it registered",
                           ["tests/test_verify.py", "tests/test_camera.py::test_learnt_map_places_a_tilted_query_by_its_camera"]),
    "verify-second": Break("the verifier places the query by its second-best registered candidate alone",
                           ["tests/test_verify.py"]),
    "camera-similarity": Break("the camera model never used: always the similarity placement",
                               ["tests/test_camera.py"]),
    "plausible-always": Break("camera.plausible accepts every pose", ["tests/test_camera.py"]),
    "attitude-ignored": Break("camera.locate ignores the attitude hint",
                              ["tests/test_camera.py::test_the_attitude_hint_places_a_high_tilted_query_where_the_images_cannot"]),
    "no-inverted-retry": Break("the verifier never tries the query with its intensities inverted",
                               ["tests/test_verify.py::test_a_contrast_inverted_query_registers_by_its_inverted_retry"]),
    "no-dense-retry": Break("the verifier never tries the dense query (contrast stretched, a training frame's keypoints)",
                            ["tests/test_verify.py::test_a_query_in_dusk_light_registers_by_the_dense_retry"]),
    "no-neighbours": Break("the verifier never tries its candidates' neighbours along their tracks",
                           ["tests/test_verify.py::test_the_dense_retry_reaches_the_track_neighbour_of_a_candidate_the_"
                            "cnn_ranked_last", "tests/test_prior_poses.py::test_seneca_img_0460_registers_to_the_track_"
                            "neighbour_of_its_candidate"]),
    "cascade-one-turn": Break("a cascade's learned stage, without a heading, tries only the CNN's quarter turn",
                              ["tests/test_verify.py::test_a_cascade_without_a_heading_tries_xfeat_at_every_quarter_"
                               "turn_with_a_training_frames_keypoints",
                               "tests/test_verify.py::test_brighton_dji_0020_over_canopy_registers_by_the_"
                               "cascade"]),
    "cascade-query-keypoints": Break("a cascade's learned stage detects the query with the query's keypoint count",
                                     ["tests/test_verify.py::test_a_cascade_without_a_heading_tries_xfeat_at_every_"
                                      "quarter_turn_with_a_training_frames_keypoints",
                                      "tests/test_verify.py::test_brighton_dji_0020_over_canopy_registers_by_"
                                      "the_cascade"]),
    "dense-turn-unchecked": Break("the dense retry's registrations are kept however they turn the query against its "
                                  "heading", ["tests/test_verify.py::test_the_dense_retry_keeps_only_registrations_that_"
                                              "turn_the_query_as_the_headings_do"]),
    "eager-retry-detection": Break("every query pays the inverted retry's detection, registered or not",
                                   ["tests/test_verify.py::test_a_query_registered_at_once_costs_no_retry_detection"]),
    "eager-plain-detection": Break("the verifier detects the query's unprepared keypoints, needed or not",
                                   ["tests/test_verify.py::test_a_query_turned_to_its_candidates_never_detects_unturned"]),
    "orb-level-corner": Break("ORB keypoints at OpenCV's p·1.2^L (not their pixel's centre, features.orb_centres)",
                              ["tests/test_features.py::test_orb_keypoints_of_an_image_turned_half_a_turn_are_its_"
                               "keypoints_turned"]),
    "xfeat-corner": Break("XFeat keypoints scaled corner to corner from the network's resized image (w/w32)",
                          ["tests/test_features.py::test_xfeat_keypoints_lie_on_the_frames_pixels_where_it_was_"
                           "resized_for_the_network"]),
    "joint-every-frame": Break("a joint PnP keeps every frame's consensus matches, however few of a frame's agree",
                               ["tests/test_camera.py::test_a_joint_pose_leaves_out_a_frame_whose_matches_mostly_"
                                "disagree"]),
    "level-never": Break("a PnP pose tilted beyond its limit is never held level (the limit ignored)",
                         ["tests/test_camera.py::test_a_pose_tilted_beyond_its_map_is_held_level_where_the_matches_"
                          "do_not_demand_the_tilt"]),
    "level-setting-ignored": Break("estimator.level_beyond_tilt never reaches the verifier (always off)",
                                   ["tests/test_verify.py::test_a_pose_is_held_level_beyond_level_beyond_tilt_times_"
                                    "its_sub_maps_largest_fitted_tilt"]),
    "roll-kept": Break("a one-way sub-map's common roll never taken off (camera.unrolled: the poses as fitted)",
                       ["tests/test_camera.py::test_a_one_way_sub_maps_common_roll_is_taken_off_and_its_ground_lies_"
                        "under_its_tags_again",
                        "tests/test_verify.py::test_a_one_way_sub_maps_common_roll_is_taken_off_at_query_time_where_"
                        "unroll_spread_deg_says_the_camera_is_level"]),
    "faiss-cross-always": Break("ORB's faiss matcher keeps only mutual nearest neighbours, whatever the matching",
                                ["tests/test_features.py::test_orb_matching_by_faiss_gives_opencvs_pairs"]),
    "lighterglue-mutual": Break("LighterGlue's matches replaced by XFeat's mutual nearest neighbours",
                                ["tests/test_features.py::test_lighterglue_registers_across_years_truer_than_mutual_"
                                 "nearest_neighbours"]),
    "upright-unsteered": Break("a steered ORB query's descriptors at each keypoint's own orientation, not the turn",
                               ["tests/test_features.py::test_orb_steered_to_a_known_turn_registers_naip_years_its_own_"
                                "orientation_cannot",
                                "tests/test_features.py::test_a_query_with_a_heading_is_steered_to_the_candidates_"
                                "upright_descriptors"]),
    "steered-one-way": Break("a steered ORB query matched to upright descriptors one-way (nearest), not mutually",
                             ["tests/test_features.py::test_a_steered_query_matches_upright_descriptors_mutually_so_"
                              "other_ground_does_not_register"]),
    "submap-fixed-length": Break("sub-maps keep submap.length_m whatever the flight's footprint",
                                 ["tests/test_learner.py::test_sub_maps_of_a_high_flight_span_a_share_of_its_"
                                  "footprint"]),
    "upright-stage-off": Break("the verifier never steers a query with a heading to its candidates' upright ones",
                               ["tests/test_features.py::test_a_query_with_a_heading_is_steered_to_the_candidates_"
                                "upright_descriptors"]),
    "predicted-ignored": Break("a registration as the hints predicted needs as many inliers as any other",
                               ["tests/test_features.py::test_a_registration_as_the_hints_predicted_needs_fewer_inliers"]),
    "estimators-every-turn": Break("the estimators learn every learnt turn of a frame, quarter turns too",
                                   ["tests/test_posenet.py"]),
    "ranges-every-turn": Break("the ranges search pools every learnt turn of the keyframes",
                               ["tests/test_search_ranges.py"]),
    "height-learnt": Break("a registered frame's height is always the estimator's",
                           ["tests/test_camera.py::test_a_query_flown_higher_than_learnt_takes_the_pose_height"]),
    "area-near-ignored": Break("a map opened by area ignores the filter's position (always the whole map's keyframes)",
                               ["tests/test_prior.py::test_opening_by_area_gives_the_same_estimates_inside_the_radius"]),
    "fusion-joint": Break("fusion \"median\" makes one joint PnP, as \"joint\" does",
                          ["tests/test_placement_fit.py"]),
    "tag-offset-uncorrected": Break("tag_offset on, the candidates flown the other way are not moved by the measured "
                                    "offset", ["tests/test_direction.py"]),
    "tag-offset-never": Break("the map never measures its tags' offset (one direction learnt or two)",
                              ["tests/test_direction.py"]),
    "fit-unchecked": Break("a sub-map's fit is never judged degenerate (factors always explain the GPS, every pose "
                           "is sane)", ["tests/test_placement_fit.py"]),
    "prior-any-path": Break("a prior pose is yawed along its neighbours' direction whatever the path (across a gap or a "
                            "turn)", ["tests/test_prior_poses.py"]),
    "fallback-spread-ignored": Break("an unregistered frame is placed at its candidates' median however far apart they "
                                     "lie", ["tests/test_prior_poses.py"]),
    "outside-sigma-ignored": Break("a registration flagged outside the map keeps its registration's σ",
                                   ["tests/test_confidence.py::test_a_registration_flagged_outside_the_map_is_as_"
                                    "unsure_as_a_frame_off_the_map"]),
    "outside-one-footprint": Break("a frame off the map has σ the map frames' RMS distance with one footprint width, "
                                   "not outside_footprints",
                                   ["tests/test_confidence.py::test_a_frame_off_the_map_is_a_few_footprints_beyond_it"]),
    "offset-unturned": Break("sigma_m ignores the map's measured tag offset for a query flown the other way",
                             ["tests/test_confidence.py::test_a_query_flown_the_other_way_carries_the_maps_measured_"
                              "tag_offset"]),
    "offset-prior-unturned": Break("sigma_m gives a map's offset prior to every query, flown the same way or not",
                                   ["tests/test_confidence.py::test_a_map_that_measured_no_tag_offset_gives_a_turned_"
                                    "query_its_prior"]),
    "lever-ignored": Break("sigma_m ignores how far the estimate lies from the frame it registered on",
                           ["tests/test_confidence.py::test_a_query_placed_beside_its_frame_carries_the_frames_lever"]),
    "neighbours-uncounted": Break("the evidence counts the registered frame's neighbours whether posed or not",
                                  ["tests/test_confidence.py::test_the_evidence_counts_the_registered_frames_posed_"
                                   "neighbours"]),
    "rival-unexplained": Break("sigma_m counts every rival, however well the registration's own σ explains it",
                               ["tests/test_confidence.py::test_a_rival_the_registration_explains_is_no_rival"]),
    "fallback-model": Break("an unregistered frame is placed by the searched sub-map's model, never at its candidates' "
                            "median", ["tests/test_prior_poses.py"]),
    "breakdown-2b-unturned": Break("benchmarks/error_breakdown.py predicts no tag offset for a query flown the other "
                                   "way (the training frame's heading taken as the query's)",
                                   ["tests/test_error_breakdown.py"]),
    "anchors-ignored": Break("a closing sub-map's fit ignores the earlier sub-maps' frames it registered to "
                             "(`posefit.Anchor`, `estimator.pose_anchor_frames`)", ["tests/test_pose_anchors.py"]),
    "tag-trusted": Break("every GPS tag of a closing sub-map is trusted (no frame is ever judged wrongly tagged)",
                         ["tests/test_prior_poses.py"]),
    "sequence-raw": Break("the sequence filter returns the raw fix", ["tests/test_sequence.py"]),
    "sequence-noweigh": Break("Localiser.localise ignores the filter's `weigh`", ["tests/test_sequence.py"]),
    "outside-never": Break("outside_map is always false", ["tests/test_sequence.py"]),
    "confidence-one": Break("every estimate's confidence is 1", ["tests/test_sequence.py"]),
    "false-level-ignored": Break("outside_map's weak registrations are those under twice RANSAC's minimum, whatever "
                                 "false registrations the map's own ground gives",
                                 ["tests/test_sequence.py::"
                                  "test_outside_map_fires_on_another_place_not_on_the_mapped_ground",
                                  "tests/test_confidence.py::test_footprints_overlap_and_the_flag",
                                  "tests/test_confidence.py::test_a_frame_of_another_flight_is_outside_the_map"]),
    "misfit-ignored": Break("sigma_m takes the map's height disagreement whole: none of it is the fit's resolution",
                            ["tests/test_confidence.py::test_a_height_disagreement_beyond_a_ground_pixel_widens_the_"
                             "registration",
                             "tests/test_confidence.py::test_sigma_follows_the_maps_gps_and_covers_a_simulated_flight"]),
    "georef-ignored": Break("sigma_m knows nothing of the map's own georeferencing error (its GPS tags' noise, its "
                            "images' disagreement with them)",
                            ["tests/test_confidence.py::test_the_maps_georeferencing_error_and_sigma_follow_its_gps",
                             "tests/test_confidence.py::test_sigma_follows_the_maps_gps_and_covers_a_simulated_flight"]),
    "gc-unfrozen": Break("fly leaves what is loaded before the flight in the cyclic collector's way",
                         ["tests/test_live.py::test_live_frame_sources_with_arrays"]),
    "onnx-spinning": Break("the backbone's onnxruntime threads busy-wait between runs",
                           ["tests/test_backbone.py::test_onnx_threads_sleep_between_runs"]),
    "gps-never-lost": Break("the GPS state never says lost", ["tests/test_live_gps.py"]),
    "fly-no-hints": Break("the live loop's hints never reach the localiser",
                          ["tests/test_live_hints.py::test_fly_hinted_by_the_autopilots_altitude_registers_a_higher_return"]),
    "mavlink-swap": Break("every autopilot route (GPS_INPUT, ExtNav, NMEA) has latitude and longitude swapped",
                          ["tests/test_mavlink.py", "tests/test_autopilot.py"]),
    "map-any-version": Break("a map is opened whatever its format version and settings, without saying which skyloc "
                             "wrote it", ["tests/test_map_versions.py"]),
    "retired-refused": Break("a setting removed since is refused at every value, so the maps that carry it no longer "
                             "open", ["tests/test_map_versions.py"]),
}


def _change_estimates(change: Callable) -> None:
    """Wrap Localiser.localise so that its estimate goes through change(localiser, estimate)."""
    from skyloc.localiser import Localiser

    real = Localiser.localise

    def localise(self, *args, **kwargs):
        estimate = real(self, *args, **kwargs)
        change(self, estimate)
        return estimate

    Localiser.localise = localise


def _move_estimates(move: Callable) -> None:
    """Every ENU estimate goes through move(localiser, enu); lat/lon/alt follow."""
    def change(loc, estimate) -> None:
        estimate.enu = np.asarray(move(loc, estimate.enu.copy()), float)
        estimate.lat, estimate.lon, estimate.alt = map(float, loc.manifest.anchor.to_geodetic(estimate.enu))

    _change_estimates(change)


class _NearestFrame:
    """Stands in for a fitted SVR: the position of the most similar of its training frames (cosine)."""

    def __init__(self, features: np.ndarray, positions: np.ndarray) -> None:
        from skyloc.descriptor import normalise

        self.features, self.positions = normalise(features), np.asarray(positions, float)

    def predict(self, features: np.ndarray) -> np.ndarray:
        from skyloc.descriptor import normalise

        return self.positions[np.argmax(normalise(np.atleast_2d(features)) @ self.features.T, axis=1)]


def _random_submap() -> None:
    """Every registered search (`skyloc.search.SEARCHES`) answers a random one of the sub-maps added to it."""
    from skyloc.search import SEARCHES, make_search
    from skyloc.search.keyframe import Match

    rng = np.random.default_rng(0)
    for cls in {type(make_search(name)) for name in SEARCHES}:
        def add(self, submap, *args, _real=cls.add, **kwargs):
            self.__dict__.setdefault("_broken_ids", set()).add(int(submap))
            return _real(self, submap, *args, **kwargs)

        def search(self, *args, _real=cls.search, **kwargs):
            match = _real(self, *args, **kwargs)
            return Match(int(rng.choice(sorted(self._broken_ids))), match.distance)

        cls.add, cls.search = add, search


def _svr_nearest() -> None:
    from skyloc.estimators import SvrModel
    from skyloc.localiser import Localiser

    real = Localiser.__init__

    def init(self, *args, **kwargs):
        real(self, *args, **kwargs)
        for s in self.submaps:
            if self.scope == "submap" and isinstance(self.models[s.id], SvrModel):
                self.models[s.id] = _NearestFrame(s.features, s.positions)
        if isinstance(self.global_model, SvrModel):
            self.global_model = _NearestFrame(np.concatenate([s.features for s in self.submaps]),
                                              np.concatenate([s.positions for s in self.submaps]))

    Localiser.__init__ = init


def _verify_offset() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier.verify

    def verify(self, *args, **kwargs):
        v = real(self, *args, **kwargs)
        return None if v is None else dataclasses.replace(v, en=np.asarray(v.en, float) + [7.0, 0.0])

    Verifier.verify = verify


def _verify_second() -> None:
    """The placement of the candidate with the second most inliers (where two registered), not the best one's."""
    from skyloc.registration import register
    from skyloc.search.verify import Verifier

    real = Verifier.verify

    def verify(self, *args, **kwargs):
        placed, place = [], register.place

        def logged(*a, **k):
            p = place(*a, **k)
            if p is not None:
                placed.append(p)
            return p

        register.place = logged
        try:
            v = real(self, *args, **kwargs)
        finally:
            register.place = place
        if v is None or len(placed) < 2:
            return v
        second = sorted(placed, key=lambda p: -p.inliers)[1]
        return dataclasses.replace(v, en=np.asarray(second.en, float).copy(), heading_deg=second.heading_deg,
                                   inliers=second.inliers, pose=None)

    Verifier.verify = verify


def _camera_similarity() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier.__init__

    def init(self, *args, **kwargs):
        real(self, *args, **kwargs)
        self.placement = "similarity"

    Verifier.__init__ = init


def _false_level_ignored() -> None:
    from skyloc.search import outside

    outside.weak_inliers = lambda *args, **kwargs: outside.WEAK_INLIERS - 1


def _misfit_ignored() -> None:
    from skyloc import confidence

    confidence._resolved = lambda disagreement, resolution: disagreement


def _georef_ignored() -> None:
    from skyloc import confidence

    confidence.map_error = lambda *args, **kwargs: confidence.MapError(float("nan"), float("nan"), float("nan"))


def _plausible_always() -> None:
    from skyloc.registration import camera

    camera.plausible = lambda *args, **kwargs: True


def _attitude_ignored() -> None:
    from skyloc.registration import camera

    real = camera.locate
    camera.locate = lambda xy, ground, K, tilt_rms=float("nan"), attitude=None: real(xy, ground, K, tilt_rms)


def _no_inverted_retry() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier._stages
    Verifier._stages = lambda self, *args, **kwargs: [s for s in real(self, *args, **kwargs) if not s[3]]


def _no_dense_retry() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier._stages
    Verifier._stages = lambda self, *args, **kwargs: [s for s in real(self, *args, **kwargs) if not s.dense]


def _cascade_one_turn() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier._stages
    Verifier._stages = lambda self, *args, **kwargs: [s._replace(turns=(0.0,)) for s in real(self, *args, **kwargs)]


def _cascade_query_keypoints() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier._stages
    Verifier._stages = lambda self, *args, **kwargs: [
        s._replace(registrar=dataclasses.replace(s.registrar, n_features=self.registrar.n_features)) if s.second else s
        for s in real(self, *args, **kwargs)]


def _no_neighbours() -> None:
    from skyloc.search.verify import Verifier

    Verifier.neighbours = lambda self, *args, **kwargs: []


def _dense_turn_unchecked() -> None:
    from skyloc.search.verify import Verifier

    Verifier._turns_as_headed = lambda self, *args, **kwargs: True


def _eager_retry_detection() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier.verify

    def verify(self, query, feature, image=None, *args, **kwargs):
        if image is not None and self.search:
            self.registrar.detect(255 - image, first_only=True)
        return real(self, query, feature, image, *args, **kwargs)
    Verifier.verify = verify


def _eager_plain_detection() -> None:
    from skyloc.search.verify import Verifier

    real = Verifier.verify

    def verify(self, query, feature, image=None, *args, **kwargs):
        if query is None and image is not None:
            query = self.registrar.detect(image, first_only=True)
        return real(self, query, feature, image, *args, **kwargs)
    Verifier.verify = verify


def _faiss_cross_always() -> None:
    from skyloc.registration import features

    real = features._hamming_match
    features._hamming_match = lambda faiss, a, b, matching, *args, **kwargs: real(faiss, a, b, "cross")


def _orb_level_corner() -> None:
    from skyloc.registration import features

    features.orb_centres = lambda xy, *args, **kwargs: xy


def _xfeat_corner() -> None:
    import numpy as np

    from skyloc.registration import features

    detect = features.XFeatFeatures.detect

    def corner(self, grey, n):
        xy, descriptors = detect(self, grey, n)
        h, w = grey.shape
        scale = np.array([w / max(32, w // 32 * 32), h / max(32, h // 32 * 32)])
        return (((xy + 0.5) / scale - 0.5) * scale if self.centred else xy).astype(np.float32), descriptors

    features.XFeatFeatures.detect = corner


def _joint_every_frame() -> None:
    import numpy as np

    from skyloc.registration import camera

    camera._consistent_groups = lambda inliers, groups: np.ones(len(groups), bool)


def _level_never() -> None:
    from skyloc.registration import camera

    locate = camera.locate

    def unlimited(*args, **kwargs):
        kwargs.pop("tilt_limit_deg", None)
        return locate(*args[:6], **kwargs)  # the 7th: the limit

    camera.locate = unlimited


def _level_setting_ignored() -> None:
    from skyloc.search import verify

    from_config = verify.Verifier.from_config.__func__

    def off(cls, *args, **kwargs):
        verifier = from_config(cls, *args, **kwargs)
        verifier.level_beyond_tilt = 0.0
        return verifier

    verify.Verifier.from_config = classmethod(off)


def _roll_kept() -> None:
    from skyloc.registration import camera

    camera.unrolled = lambda poses, beyond_deg: poses


def _lighterglue_mutual() -> None:
    from skyloc.registration import features, lighterglue

    lighterglue.match = lambda xy_a, a, size_a, xy_b, b, *args, **kwargs: features.get("xfeat").match(a, b, "nearest")


def _upright_unsteered() -> None:
    from skyloc.registration import features

    real = features.OpenCVFeatures.detect
    features.OpenCVFeatures.detect = lambda self, grey, n, angle=None, *args, **kwargs: real(self, grey, n)


def _steered_one_way() -> None:
    from skyloc.registration import register

    register.STEERED_MATCHING = "nearest"


def _submap_fixed_length() -> None:
    from skyloc import learner

    learner.Learner._lengthen = lambda self, *args, **kwargs: None


def _upright_stage_off() -> None:
    from skyloc.search import verify

    real = verify.Verifier._stages
    verify.Verifier._stages = lambda self, scales, heading, *args, **kwargs: real(self, scales, False)


def _predicted_ignored() -> None:
    from skyloc.registration import features

    for name, n in features.MIN_INLIERS.items():
        features.MIN_INLIERS_PREDICTED[name] = n
    features.XFeatFeatures.min_predicted = features.MIN_INLIERS["xfeat"]


def _estimators_every_turn() -> None:
    from skyloc import learner

    learner.learnt_rows = lambda estimator, rotations: np.ones(len(rotations), bool)


def _ranges_every_turn() -> None:
    from skyloc import localiser, search

    localiser.add_submap = lambda s, name, submap: search.add_submap(s, "cnn", submap)


def _height_learnt() -> None:
    from skyloc.localiser import Localiser

    Localiser._height = lambda self, verified, learnt: learnt


def _fusion_joint() -> None:
    from skyloc.search.verify import Verifier

    Verifier._pose = lambda self, size, chosen, *args, **kwargs: self._locate(size, chosen, *args, **kwargs)


def _tag_offset_uncorrected() -> None:
    from skyloc.search.verify import Verifier

    Verifier._shift = lambda self, *args, **kwargs: np.zeros(2)


def _tag_offset_never() -> None:
    from skyloc.registration import offset

    offset.measure = lambda *args, **kwargs: None


def _fit_unchecked() -> None:
    from skyloc.registration import camera, factorfit

    factorfit.explains_gps = lambda *args, **kwargs: True
    camera.sane = lambda poses, *args, **kwargs: np.ones(len(poses.angles), bool)


def _prior_any_path() -> None:
    from skyloc.registration import posefit

    real = posefit.track_azimuth
    posefit.track_azimuth = lambda centres, straight_deg=0.0: real(centres)


def _breakdown_2b_unturned() -> None:
    sys.path.insert(0, str(TESTS.parent / "benchmarks"))
    import error_breakdown

    real = error_breakdown.two_b
    error_breakdown.two_b = lambda b, trained_deg, query_deg, *args, **kwargs: real(b, query_deg, query_deg)


def _anchors_ignored() -> None:
    from skyloc.registration import posefit

    real = posefit.fit_poses
    posefit.fit_poses = lambda c, p, s, f, y, h, anchors=(), anchor_cap=0.0: real(c, p, s, f, y, h, (), anchor_cap)


def _fallback_spread_ignored() -> None:
    from skyloc import fallback

    fallback.SPREAD_FOOTPRINTS = float("inf")


def _map_any_version() -> None:
    from skyloc import mapversion

    mapversion.check_readable = lambda *args, **kwargs: None


def _retired_refused() -> None:
    from skyloc import config

    config.retired = lambda *args, **kwargs: False


def _gc_unfrozen() -> None:
    import gc

    gc.freeze = lambda: None


def _onnx_spinning() -> None:
    import onnxruntime as ort

    add = ort.SessionOptions.add_session_config_entry
    ort.SessionOptions.add_session_config_entry = (
        lambda self, key, value: None if key == "session.intra_op.spin_duration_us" else add(self, key, value))


def _outside_sigma_ignored() -> None:
    from skyloc import confidence

    real = confidence.sigma_m
    confidence.sigma_m = lambda terms, config, registered, outside_map=False: real(
        terms, config, registered, outside_map and not registered)


def _outside_one_footprint() -> None:
    from dataclasses import replace

    from skyloc import confidence

    real = confidence.sigma_m
    confidence.sigma_m = lambda terms, config, registered, outside_map=False: real(
        terms, replace(config, outside_footprints=1.0), registered, outside_map)


def _offset_unturned() -> None:
    from skyloc import confidence

    confidence.turned_offset = lambda verified, verifier: (float("nan"), float("nan"))


def _offset_prior_unturned() -> None:
    from skyloc import confidence

    prior = confidence._offset_prior
    confidence._offset_prior = lambda terms, config, d: prior(terms | {"turn_deg": 180.0}, config, d)


def _lever_ignored() -> None:
    from skyloc import confidence

    lever = confidence._lever
    confidence._lever = lambda verified, frames: (0.0, lever(verified, frames)[1])


def _neighbours_uncounted() -> None:
    from skyloc import confidence

    def counted(verified, frames):
        if frames is None or frames.poses is None:
            return float("nan")
        return float(sum(0 <= j < len(frames.track) for j in (verified.frame - 2, verified.frame - 1,
                                                               verified.frame + 1, verified.frame + 2)))
    confidence.posed_neighbours = counted


def _rival_unexplained() -> None:
    from skyloc import confidence

    confidence._rival = lambda terms, config, own: terms["rival_m"]


def _fallback_model() -> None:
    from skyloc import fallback

    fallback.candidates_median = lambda verifier, feature, enu, *args, **kwargs: enu


def _tag_trusted() -> None:
    import numpy as np

    from skyloc.registration import tagcheck

    tagcheck.TagCheck.flag = lambda self, track, offsets, keypoints, courses: np.zeros(len(track), bool)


def _sequence_raw() -> None:
    from skyloc.search.sequence import SequenceFilter

    real = SequenceFilter.localise

    def localise(self, *args, **kwargs):
        filtered = real(self, *args, **kwargs)
        return dataclasses.replace(filtered, estimate=filtered.raw, rejected=False)

    SequenceFilter.localise = localise


def _sequence_noweigh() -> None:
    from skyloc.localiser import Localiser

    real = Localiser.localise

    def localise(self, *args, **kwargs):
        kwargs.pop("weigh", None)
        return real(self, *args[:1], **kwargs)

    Localiser.localise = localise


def _area_near_ignored() -> None:
    from skyloc.localiser import Localiser

    real = Localiser._follow
    Localiser._follow = lambda self, near, feature, *args, **kwargs: real(self, None, feature, *args, **kwargs)


def _gps_never_lost() -> None:
    from skyloc.live.gps import GpsState

    GpsState.update = lambda self, *args, **kwargs: True


def _mavlink_swap() -> None:
    from skyloc.live.extnav import ExtNav
    from skyloc.live.gps_input import GpsInput
    from skyloc.live.nmea import NmeaOut

    for route in (GpsInput, ExtNav, NmeaOut):
        def send(self, fix, *args, _real=route.send, **kwargs):
            return _real(self, dataclasses.replace(fix, lat=fix.lon, lon=fix.lat), *args, **kwargs)

        route.send = send


def _fly_no_hints() -> None:
    from skyloc.search.sequence import SequenceFilter

    real = SequenceFilter.localise

    def localise(self, image, time, hint=None):
        return real(self, image, time)

    SequenceFilter.localise = localise


def apply(name: str) -> None:
    """Break the method in this process (see BREAKS)."""
    if name == "centre":
        _move_estimates(lambda loc, enu: np.concatenate([s.track for s in loc.submaps]).mean(0))
    elif name == "first":
        _move_estimates(lambda loc, enu: loc.submaps[0].track[0])
    elif name == "swap":
        _move_estimates(lambda loc, enu: enu[[1, 0, 2]])
    elif name == "offset":
        _move_estimates(lambda loc, enu: enu + np.array([10.0, 0.0, 0.0]))
    elif name == "outside-never":
        _change_estimates(lambda loc, e: setattr(e, "outside_map", False))
    elif name == "confidence-one":
        _change_estimates(lambda loc, e: setattr(e, "confidence", 1.0))
    elif name in BREAKS:
        {"random-submap": _random_submap, "svr-nearest": _svr_nearest, "verify-offset": _verify_offset,
         "verify-second": _verify_second, "camera-similarity": _camera_similarity,
         "plausible-always": _plausible_always, "false-level-ignored": _false_level_ignored,
         "misfit-ignored": _misfit_ignored, "attitude-ignored": _attitude_ignored,
         "no-inverted-retry": _no_inverted_retry, "predicted-ignored": _predicted_ignored,
         "no-dense-retry": _no_dense_retry, "no-neighbours": _no_neighbours,
         "dense-turn-unchecked": _dense_turn_unchecked,
         "cascade-one-turn": _cascade_one_turn, "cascade-query-keypoints": _cascade_query_keypoints,
         "lighterglue-mutual": _lighterglue_mutual,
         "upright-unsteered": _upright_unsteered, "upright-stage-off": _upright_stage_off,
         "submap-fixed-length": _submap_fixed_length, "steered-one-way": _steered_one_way,
         "eager-retry-detection": _eager_retry_detection, "faiss-cross-always": _faiss_cross_always,
         "orb-level-corner": _orb_level_corner, "xfeat-corner": _xfeat_corner, "joint-every-frame": _joint_every_frame,
         "level-never": _level_never, "level-setting-ignored": _level_setting_ignored,
         "roll-kept": _roll_kept,
         "eager-plain-detection": _eager_plain_detection,
         "sequence-raw": _sequence_raw, "sequence-noweigh": _sequence_noweigh,
         "gps-never-lost": _gps_never_lost, "mavlink-swap": _mavlink_swap, "fly-no-hints": _fly_no_hints,
         "estimators-every-turn": _estimators_every_turn, "ranges-every-turn": _ranges_every_turn,
         "height-learnt": _height_learnt, "georef-ignored": _georef_ignored,
         "area-near-ignored": _area_near_ignored, "fusion-joint": _fusion_joint,
         "fit-unchecked": _fit_unchecked, "prior-any-path": _prior_any_path,
         "tag-offset-never": _tag_offset_never, "tag-offset-uncorrected": _tag_offset_uncorrected,
         "tag-trusted": _tag_trusted, "fallback-model": _fallback_model,
         "breakdown-2b-unturned": _breakdown_2b_unturned, "anchors-ignored": _anchors_ignored,
         "fallback-spread-ignored": _fallback_spread_ignored, "outside-sigma-ignored": _outside_sigma_ignored,
         "outside-one-footprint": _outside_one_footprint, "offset-unturned": _offset_unturned,
         "rival-unexplained": _rival_unexplained, "offset-prior-unturned": _offset_prior_unturned,
         "lever-ignored": _lever_ignored, "neighbours-uncounted": _neighbours_uncounted,
         "map-any-version": _map_any_version, "retired-refused": _retired_refused,
         "gc-unfrozen": _gc_unfrozen, "onnx-spinning": _onnx_spinning}[name]()
    else:
        raise ValueError(f"unknown break {name!r} (known: {', '.join(BREAKS)})")


def run_tests(name: str, tests: list[str], hook: Path, marks: str = "slow or not slow") -> dict[str, str]:
    """Run these tests (all: the whole suite) with one break applied everywhere: node id → outcome."""
    path = os.pathsep.join(p for p in (str(hook), os.environ.get("PYTHONPATH", "")) if p)
    report = hook / f"{name}.json"
    env = {**os.environ, ENV: name, REPORT_ENV: str(report), "PYTHONPATH": path}
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", marks, "-p", "no:cacheprovider",
                    "-p", "mutation_plugin", *tests], cwd=TESTS.parent, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.loads(report.read_text()) if report.exists() else {}


def main(argv: list[str]) -> int:
    every, marks = "--all-tests" in argv, "not slow" if "--fast" in argv else "slow or not slow"
    names = [a for a in argv if a not in ("--all-tests", "--fast")] or list(BREAKS)
    unknown = [n for n in names if n not in BREAKS]
    if unknown:
        print(f"unknown break(s) {', '.join(unknown)}; known: {', '.join(BREAKS)}", file=sys.stderr)
        return 2
    holes = []
    with tempfile.TemporaryDirectory() as tmp:
        hook = Path(tmp)
        (hook / "sitecustomize.py").write_text(SITE)
        (hook / "mutation_plugin.py").write_text(PLUGIN)
        wanted = [] if every else list(dict.fromkeys(t for n in names for t in BREAKS[n].tests))
        baseline = run_tests("none", wanted, hook, marks)
        bad = sorted(t for t, o in baseline.items() if o not in ("passed", "skipped"))
        print(f"unbroken: {len(baseline)} tests, {len(bad)} failed{': ' + ', '.join(bad) if bad else ''}",
              flush=True)
        for name in names:
            outcomes = run_tests(name, [] if every else BREAKS[name].tests, hook, marks)
            fresh = {t: o for t, o in outcomes.items() if baseline.get(t) == "passed"}
            caught = sorted(t for t, o in fresh.items() if o == "assertion")
            crashed = sorted(f"{t} ({o})" for t, o in fresh.items() if o.startswith("error"))
            if not caught:
                holes.append(name)
            print(f"\n{name} ({BREAKS[name].what}): {len(caught)} of {len(outcomes)} tests failed on an assertion"
                  + "".join(f"\n  {t}" for t in caught)
                  + (f"\n  raised (not counted): {len(crashed)}" + "".join(f"\n    {t}" for t in crashed)
                     if crashed else ""), flush=True)
    print(f"\nnot caught by any assertion: {', '.join(holes)}" if holes else "\nevery break is caught by an assertion")
    return 1 if holes else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
