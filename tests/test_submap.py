import numpy as np

from skyloc.submap import CellSegmenter, Closing, Segmenter, cell_of, keyframe_indices, spread_keyframes


def closes(seg: Segmenter, xs) -> list[int]:
    return [i for i, x in enumerate(xs) if seg.add(np.array([x, 0.0, 0.0]))]


def test_closes_after_length_exceeded():
    seg = Segmenter(length_m=100, min_frames=1)
    # path since the sub-map's first frame exceeds 100 m on the frame at 110 m (12th frame, index 11)
    assert closes(seg, [10.0 * i for i in range(30)])[:2] == [11, 23]


def test_min_frames_holds_a_sub_map_open():
    seg = Segmenter(length_m=100, min_frames=5)
    assert closes(seg, [60.0 * i for i in range(12)]) == [4, 9]


def test_gap_between_sub_maps_is_not_counted():
    seg = Segmenter(length_m=15, min_frames=1)
    assert closes(seg, [0, 10, 20, 1000, 1010, 1020]) == [2, 5]
    assert seg.open_frames == 0


def test_keyframes():
    assert keyframe_indices(11, 3) == [0, 5, 10]
    assert keyframe_indices(2, 3) == [0, 1]
    assert keyframe_indices(1, 3) == [0]
    assert keyframe_indices(20, 5) == [0, 5, 10, 14, 19]
    assert keyframe_indices(0, 3) == []


# --- cells ----------------------------------------------------------------------------------------------------


def lawnmower(lines: list[float], xs: list[float]) -> list[np.ndarray]:
    """ENU positions of east–west lines at the given norths, flown in alternating directions."""
    points = []
    for k, north in enumerate(lines):
        points += [np.array([x, north, 0.0]) for x in (xs if k % 2 == 0 else xs[::-1])]
    return points


def closings(seg: CellSegmenter, points) -> list[tuple[int, Closing]]:
    """(index of the frame whose arrival closed it, closing) for every closing while feeding the points."""
    return [(i, c) for i, p in enumerate(points) if (c := seg.add(p)) is not None]


def test_cell_of_is_a_grid_centred_on_the_origin():
    assert cell_of(np.array([0.0, 0.0, 5.0]), 100) == (0, 0)
    assert cell_of(np.array([-0.1, 0.1, 0.0]), 100) == (0, 0)  # the anchor's line is not on a cell's edge
    assert cell_of(np.array([49.9, -50.1, 0.0]), 100) == (0, -1)
    assert cell_of(np.array([-100.0, 250.0, 0.0]), 100) == (-1, 3)


def test_a_revisit_joins_the_cell_it_revisits():
    # two lines 40 m apart in the same row of 100 m cells, frames every 20 m from x = -40 to 340: 5 a cell a line
    points = lawnmower([-20.0, 20.0], [-40.0 + 20 * i for i in range(20)])
    seg = CellSegmenter(cell_m=100, min_frames=5)
    found = closings(seg, points)
    first = [c for _, c in found if not c.revisit]
    assert [c.cell for c in first] == [(0, 0), (1, 0), (2, 0), (3, 0)]  # leaving each cell of the first line
    assert [c.frames for c in first[:2]] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    # the way back: cell 3 is entered at the turn (its frames 15-19 then 20-24 are one visit), then 2, 1
    assert (found[3][0], found[3][1].cell, found[3][1].frames) == (25, (3, 0), list(range(15, 25)))
    revisits = [c for _, c in found if c.revisit]
    assert [(c.cell, c.frames) for c in revisits] == [((2, 0), list(range(25, 30))), ((1, 0), list(range(30, 35)))]
    assert [(c.cell, c.frames, c.revisit) for c in seg.flush()] == [((0, 0), list(range(35, 40)), True)]
    assert seg.open_frames == 0 and seg.flush() == []


def test_a_short_visit_stays_pending_until_a_later_visit_or_flush():
    seg = CellSegmenter(cell_m=100, min_frames=5)
    # 3 frames in cell (0, 0), then 5 in (1, 0), back to (0, 0) for 2, away to (1, 0) again
    points = [np.array([x - 50.0, 0.0, 0.0]) for x in (10, 40, 70, 110, 130, 150, 170, 190, 60, 30, 120)]
    found = closings(seg, points)
    assert [(i, c.cell, c.frames) for i, c in found] == [(8, (1, 0), [3, 4, 5, 6, 7]), (10, (0, 0), [0, 1, 2, 8, 9])]
    assert seg.pending((1, 0)) == [10]
    seg2 = CellSegmenter(cell_m=100, min_frames=5)
    assert closings(seg2, points[:3] + points[3:5]) == []  # 3 then 2 frames: neither cell has 5
    assert seg2.open_frames == 5
    assert sorted((c.cell, c.frames, c.revisit) for c in seg2.flush()) == [((0, 0), [0, 1, 2], False),
                                                                           ((1, 0), [3, 4], False)]


def test_cells_known_from_an_earlier_flight_are_revisits_at_once():
    seg = CellSegmenter(cell_m=100, min_frames=5, mapped={(0, 0)})
    found = closings(seg, [np.array([x, 0.0, 0.0]) for x in (-40, 0, 100)])
    assert [(c.cell, c.frames, c.revisit) for _, c in found] == [((0, 0), [0, 1], True)]


def test_spread_keyframes_cover_the_cell():
    track = np.array([[x, y, 0.0] for y in (0.0, 50.0) for x in (0.0, 25.0, 50.0, 75.0)])
    picks = spread_keyframes(track, 3)
    assert len(picks) == 3 and len({tuple(track[k, :2]) for k in picks}) == 3
    assert np.ptp(track[picks, 0]) >= 50 and np.ptp(track[picks, 1]) == 50  # both lines and both ends of the cell
    assert spread_keyframes(track[:2], 3) == [0, 1] and spread_keyframes(track[:0], 3) == []
