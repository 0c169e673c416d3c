"""evaluate's errors: horizontal is the headline, the vertical and the 3-D error beside it."""

import numpy as np
import pytest

from skyloc.evaluate import errors


def test_a_frame_registered_at_another_height_is_off_by_its_horizontal_error():
    truth = np.array([[0.0, 0.0, 30.0], [10.0, 0.0, 30.0]])
    estimate = truth + [[0.3, 0.4, -30.0], [0.0, -1.0, 0.0]]  # the first placed 0.5 m off, at the learnt height
    e = errors(estimate, truth)
    assert e["error_m"]["max"] == pytest.approx(1.0) and e["error_m"]["mean"] == pytest.approx(0.75)
    assert e["vertical_error_m"]["max"] == pytest.approx(30.0) and e["vertical_error_m"]["median"] == pytest.approx(15.0)
    assert e["error_3d_m"]["max"] == pytest.approx(np.hypot(0.5, 30.0))
    assert np.isnan(errors(np.zeros((0, 3)), np.zeros((0, 3)))["error_m"]["mean"])  # nothing placed
