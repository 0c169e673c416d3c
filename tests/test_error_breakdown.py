"""benchmarks/error_breakdown.py: a large error taken apart (docs/registration.md, "Eighth round: the splits frame by
frame"). Its sign conventions decide which cause a frame is given, so they are checked here on known geometry."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import error_breakdown as eb  # noqa: E402

from skyloc.registration.offset import TagOffset  # noqa: E402

# seneca-lines' tags off its images (t15z3, `bench_tag_offset.py`): along the flight, to its right; Seneca's mount angle
B = TagOffset(-3.5, 2.4, 0.5, 30, mount_deg=-8.8)


def test_the_error_reads_along_and_right_of_the_course():
    assert eb.heading_frame(np.array([1.0, 0.0]), 90.0) == pytest.approx((1.0, 0.0), abs=1e-9)  # east, flying east
    assert eb.heading_frame(np.array([0.0, -1.0]), 90.0) == pytest.approx((0.0, 1.0), abs=1e-9)  # south is right
    assert eb.heading_frame(np.array([1.0, 0.0]), 0.0) == pytest.approx((0.0, 1.0), abs=1e-9)  # flying north


def test_a_query_flown_back_is_off_by_minus_two_b_in_its_own_frame_and_one_flown_alike_by_nothing():
    for course in (0.0, 63.0, 243.0):
        up = course + B.mount_deg  # the image's "up", as the registration sees it
        along, right = eb.heading_frame(eb.two_b(B, up + 180.0, up), course)
        assert (along, right) == pytest.approx((7.0, -4.8), abs=1e-6)  # t15z3's predicted −2b on seneca-lines
        assert np.allclose(eb.two_b(B, up, up), 0.0)
        assert np.allclose(eb.two_b(None, up + 180.0, up), 0.0)


def row(error: float, **terms) -> dict:
    base = {"registered": True, "error": error, "best": float("nan"), "tilt": 1.0, "sim": error, "after": error,
            "pass": 0.0}
    return {**base, **terms}


def test_each_cause_is_named_where_its_figures_say_so():
    assert eb.causes(row(60.0, registered=False), 5.0) == "fallback"
    assert eb.causes(row(25.0, best=3.0), 5.0) == "candidate"
    assert eb.causes(row(16.0, tilt=12.3, sim=2.0), 5.0) == "tilt"  # thermal-m3t's 0035
    assert eb.causes(row(19.0, after=7.3), 5.0) == "2b"  # an m2ea frame flown back
    assert eb.causes(row(19.5, **{"pass": 19.5}), 5.0) == "tags"  # Seneca's IMG_0596
    assert eb.causes(row(15.0), 5.0) == "?"
