"""ROS 1 and ROS 2 bags (written here with rosbags' writers): images paired with the nearest NavSatFix."""

import cv2
import numpy as np
import pytest
from live_helpers import nearest_training_m, out_and_back, small_config
from rosbags.typesys import Stores, get_typestore

from skyloc.errors import SkylocError
from skyloc.io.image import load_image
from skyloc.io.rosbag import BagSource
from skyloc.io.source import ManifestSource, open_source
from skyloc.live.fly import FlyOptions, fly


def write_bag(path, frames, ros1: bool, compressed: bool, extra_image_topic: bool = False, drop_fix=(), no_fix=()):
    """Images at each frame's time + 0.1 s; a fix at each frame's time, except `drop_fix`; status −1 at `no_fix`."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer
        writer = Writer(path, version=8)
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        cam = writer.add_connection("/camera/image", image_type, typestore=store)
        gps = writer.add_connection("/gps/fix", "sensor_msgs/msg/NavSatFix", typestore=store)
        if extra_image_topic:
            writer.add_connection("/other/image", image_type, typestore=store)
        serialise = store.serialize_ros1 if ros1 else store.serialize_cdr

        def header(t):
            sec = int(t)
            return T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=T["builtin_interfaces/msg/Time"](
                sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id="cam")

        for i, f in enumerate(frames):
            if i not in drop_fix:
                status = T["sensor_msgs/msg/NavSatStatus"](status=-1 if i in no_fix else 0, service=1)
                msg = T["sensor_msgs/msg/NavSatFix"](header(f.time), status, f.fix.lat, f.fix.lon, f.fix.alt,
                                                     np.zeros(9), 0)
                writer.write(gps, int(f.time * 1e9), serialise(msg, msg.__msgtype__))
            rgb = load_image(f.path)
            t = f.time + 0.1
            if compressed:
                data = np.frombuffer(cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes(), np.uint8)
                msg = T["sensor_msgs/msg/CompressedImage"](header(t), "png", data)
            else:
                bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
                msg = T["sensor_msgs/msg/Image"](header(t), bgr.shape[0], bgr.shape[1], "bgr8", 0, bgr.shape[1] * 3,
                                                 bgr.reshape(-1))
            writer.write(cam, int(t * 1e9), serialise(msg, msg.__msgtype__))


@pytest.mark.parametrize("ros1, compressed", [(False, True), (True, False)])
def test_bag_frames_pair_with_nearest_fix(tmp_path, ros1, compressed):
    frames = list(ManifestSource(out_and_back(tmp_path, length=6)).frames())
    bag = tmp_path / ("flight.bag" if ros1 else "flight_ros2")
    write_bag(bag, frames, ros1, compressed, drop_fix={3}, no_fix={5})
    source = open_source(bag)
    assert isinstance(source, BagSource) and source.altitude_datum == "ellipsoid"
    got = list(source.frames())
    assert len(got) == 12 and [g.time for g in got] == pytest.approx([f.time + 0.1 for f in frames])
    np.testing.assert_array_equal(got[0].image, load_image(frames[0].path))
    assert got[0].fix.lat == frames[0].fix.lat and got[0].fix.time == frames[0].time
    assert got[3].fix is None  # frame 3's own fix is missing: the nearest is 0.9 s away, beyond 0.5 s
    assert got[4].fix.time == frames[4].time and got[5].fix is None  # status −1 means no fix
    loose = list(BagSource(bag, tolerance_s=1.0).frames())
    assert loose[3].fix.time == frames[4].time  # 0.9 s after, nearer than the one 1.1 s before


def test_bag_topics_chosen_or_named(tmp_path):
    frames = list(ManifestSource(out_and_back(tmp_path, length=3)).frames())
    bag = tmp_path / "two"
    write_bag(bag, frames, ros1=False, compressed=True, extra_image_topic=True)
    with pytest.raises(SkylocError, match="several image topics: /camera/image, /other/image; name one"):
        list(BagSource(bag).frames())
    assert len(list(BagSource(bag, image_topic="/camera/image").frames())) == 6
    with pytest.raises(SkylocError, match="no image topic '/nope'"):
        list(BagSource(bag, image_topic="/nope").frames())
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    with pytest.raises(SkylocError, match="junk.bag: cannot read the bag .*magic"):
        list(open_source(tmp_path / "junk.bag").frames())


def test_fly_a_bag(tmp_path, describer):
    frames = list(ManifestSource(out_and_back(tmp_path)).frames())
    write_bag(tmp_path / "bag", frames, ros1=False, compressed=True)
    report = fly(BagSource(tmp_path / "bag"), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(gps_loss=(39.5, None), status=False), describer)
    assert report.learnt == 40 and report.localised == 40 and np.median(report.errors_m) < 0.5 * nearest_training_m()
