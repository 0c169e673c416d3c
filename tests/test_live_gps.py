"""GPS state: lost on no fix, below 3-D, stale or jumping; regained after N good fixes in a row."""

from skyloc.io.source import Fix
from skyloc.live.gps import GpsConfig, GpsState

DEG_PER_M = 1 / 111_320.0


def fix(t, north_m=0.0, fix_type=3, at=None):
    return Fix(46.0 + north_m * DEG_PER_M, 7.0, 500.0, t if at is None else at, fix_type)


def test_good_flight_stays_good_and_records_nothing():
    gps = GpsState()
    assert all(gps.update(t, fix(t, 10.0 * t)) for t in range(20))
    assert gps.transitions == []


def test_each_cause_of_loss_and_regain_after_n_good_fixes():
    gps = GpsState(GpsConfig(timeout_s=2.0, max_speed_mps=30.0, regain_fixes=3))
    assert gps.update(0, fix(0))
    assert not gps.update(1, None)  # no fix
    assert [gps.update(t, fix(t, 10.0 * t)) for t in (2, 3, 4)] == [False, False, True]
    assert not gps.update(5, fix(5, 50.0, fix_type=2))  # 2-D only
    assert [gps.update(t, fix(t, 10.0 * t)) for t in (6, 7, 8)] == [False, False, True]
    assert not gps.update(9, fix(9, 90.0, at=6.5))  # the last fix is 2.5 s old
    assert [gps.update(t, fix(t, 10.0 * t)) for t in (10, 11, 12)] == [False, False, True]
    assert not gps.update(13, fix(13, 130.0 + 500.0))  # 500 m in a second: a jump (spoofed or multipath)
    assert not gps.update(14, fix(14, 640.0))  # still far from the last trusted fix: not a good fix
    assert [gps.update(t, fix(t, 10.0 * t)) for t in (15, 16, 17)] == [False, False, True]
    reasons = [(t.time, t.good, t.reason.split(" (")[0]) for t in gps.transitions]
    assert reasons == [(1, False, "no fix"), (4, True, "3 good fixes in a row"), (5, False, "fix type 2"),
                       (8, True, "3 good fixes in a row"), (9, False, "stale fix"), (12, True, "3 good fixes in a row"),
                       (13, False, "jump"), (17, True, "3 good fixes in a row")]


def test_a_bad_fix_in_the_streak_restarts_it():
    gps = GpsState(GpsConfig(regain_fixes=2))
    gps.update(0, None)
    steps = ((1, fix(1)), (2, None), (3, fix(3)), (4, fix(4)))
    assert [gps.update(t, f) for t, f in steps] == [False, False, False, True]


def test_a_flight_that_starts_without_gps_starts_lost():
    gps = GpsState()
    assert not gps.update(0, None) and gps.transitions[0].reason == "no fix"
