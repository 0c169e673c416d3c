"""Heading truth: the simulator's yaw column and DJI's XMP; errors wrap round north."""

import csv

import numpy as np
import pytest

from skyloc.heading import heading_error, true_headings
from skyloc.io.sources import read_manifest

from conftest import DATA, need_data, write_line_flight


def test_heading_error_wraps_round_north():
    np.testing.assert_allclose(heading_error([359.0, 10.0, 90.0, np.nan], [1.0, 350.0, 270.0, 5.0])[:3],
                               [2.0, 20.0, 180.0])
    assert np.isnan(heading_error([np.nan], [3.0])[0])


def test_simulator_yaw_column_is_read(tmp_path):
    path = write_line_flight(tmp_path, [0.0, 10.0, 20.0])
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    rows[0].append("yaw_deg")
    for r, yaw in zip(rows[1:], ("12.5", "", "270")):
        r.append(yaw)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)
    found = true_headings(read_manifest(path))
    assert list(found) == ["yaw_deg"]
    np.testing.assert_array_equal(np.isnan(found["yaw_deg"]), [False, True, False])
    assert found["yaw_deg"][2] == 270.0


def test_no_heading_truth_gives_nothing(tmp_path):
    assert true_headings(read_manifest(write_line_flight(tmp_path, [0.0, 10.0]))) == {}


@pytest.mark.slow
def test_brighton_xmp_yaws():
    need_data(DATA / "brighton" / "test.csv")
    found = true_headings(read_manifest(DATA / "brighton" / "test.csv"))
    assert set(found) == {"GimbalYawDegree", "FlightYawDegree"}
    assert np.isfinite(found["GimbalYawDegree"]).all() and found["GimbalYawDegree"][0] == pytest.approx(44.2)
