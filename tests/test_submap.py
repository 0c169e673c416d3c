import numpy as np

from skyloc.submap import Segmenter, keyframe_indices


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
