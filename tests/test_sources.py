"""Flight readers: CSV manifests and folders of geotagged images (EXIF GPS, DJI XMP)."""

import csv
import io
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import ExifTags, Image
from PIL.TiffImagePlugin import IFDRational

from skyloc.errors import SkylocError
from skyloc.io.sources import parse_time, read_flight, read_image_folder, read_manifest

from conftest import DATA, geodetic_distance, need_data

XMP_HEADER = b"http://ns.adobe.com/xap/1.0/\x00"


def _dms(value: float) -> tuple:
    """Decimal degrees → EXIF degrees, minutes, seconds rationals."""
    value = abs(value)
    deg = int(value)
    minutes = int((value - deg) * 60)
    seconds = (value - deg - minutes / 60) * 3600
    return IFDRational(deg), IFDRational(minutes), IFDRational(round(seconds * 10000), 10000)


def write_jpeg(path: Path, gps: tuple | None = None, taken: str | None = None, xmp: str | None = None) -> Path:
    """A tiny JPEG with optional EXIF GPS (lat, lon, alt), DateTimeOriginal and an XMP packet."""
    exif = Image.Exif()
    if gps is not None:
        lat, lon, alt = gps
        exif[ExifTags.IFD.GPSInfo] = {
            1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon),
            5: b"\x00" if alt >= 0 else b"\x01", 6: IFDRational(round(abs(alt) * 1000), 1000)}
    if taken is not None:
        exif.get_ifd(ExifTags.IFD.Exif)[0x9003] = taken
    buf = io.BytesIO()
    Image.fromarray(np.full((16, 24, 3), 90, np.uint8)).save(buf, "JPEG", exif=exif)
    data = buf.getvalue()
    if xmp is not None:
        body = XMP_HEADER + xmp.encode()
        data = data[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + data[2:]
    path.write_bytes(data)
    return path


def dji_xmp(attributes: dict | None = None, elements: dict | None = None) -> str:
    """A DJI-like XMP packet with drone-dji fields as attributes and/or elements."""
    attrs = " ".join(f'drone-dji:{k}="{v}"' for k, v in (attributes or {}).items())
    elems = "".join(f"<drone-dji:{k}>{v}</drone-dji:{k}>" for k, v in (elements or {}).items())
    return ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
            '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            f'<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" {attrs}>'
            f"{elems}</rdf:Description></rdf:RDF></x:xmpmeta><?xpacket end=\"w\"?>")


def write_csv(path: Path, rows: list[list], header=("file", "lat", "lon", "alt", "time")) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    return path


# --- manifest ---------------------------------------------------------------------------------

def test_manifest_files_beside_csv_or_in_images(tmp_path):
    write_jpeg(tmp_path / "a.jpg")
    (tmp_path / "images").mkdir()
    write_jpeg(tmp_path / "images" / "b.jpg")
    flight = read_manifest(write_csv(tmp_path / "m.csv", [
        ["b.jpg", 46.5, 7.25, 500, "2016:06:23 16:32:06"],
        ["a.jpg", 46.6, 7.26, 510.5, "2016:06:23 16:31:59"]]))
    assert [f.path for f in flight.frames] == [tmp_path / "images" / "b.jpg", tmp_path / "a.jpg"]  # row order kept
    assert (flight.frames[1].lat, flight.frames[1].lon, flight.frames[1].alt) == (46.6, 7.26, 510.5)
    assert flight.frames[0].time == 1466699526.0
    assert flight.altitude_datum == "unknown" and flight.source == tmp_path / "m.csv"


def test_manifest_extra_columns_spaces_and_no_time(tmp_path):
    write_jpeg(tmp_path / "a.jpg")
    path = tmp_path / "m.csv"
    path.write_text(" Lat , file ,lon, alt ,note\n1.5,a.jpg,2.5,3,hello\n\n")
    (frame,) = read_manifest(path).frames
    assert (frame.lat, frame.lon, frame.alt, frame.time) == (1.5, 2.5, 3.0, None)


@pytest.mark.parametrize("text, expected", [
    ("12.5", 12.5),
    ("2016:06:23 16:31:59", 1466699519.0),
    ("2016:06:23 16:31:59.25", 1466699519.25),
    ("2016-06-23T16:31:59", 1466699519.0),
    ("2016-06-23T16:31:59Z", 1466699519.0),
    ("2016-06-23T18:31:59+02:00", 1466699519.0),
    ("yesterday", None),
    ("nan", None),
])
def test_parse_time(text, expected):
    assert parse_time(text) == expected


@pytest.mark.parametrize("rows, header, message", [
    ([["a.jpg", 1, 2, 3, ""]], ("file", "lat", "lon"), r"header lacks column\(s\) alt"),
    ([], ("file", "lat", "lon", "alt"), "no frames"),
    ([["nothere.jpg", 1, 2, 3, ""]], None, r"no frames \(e\.g\. nothere\.jpg: line 2: image not found .*images/nothere"),
    ([["a.jpg", 1, 2, 3, ""], ["a.jpg", "north", 2, 3, ""]], None, r"line 3 \(a\.jpg\): lat is not a number"),
    ([["a.jpg", 1, "nan", 3, ""]], None, r"no frames \(e\.g\. a\.jpg: line 2: no GPS fix"),
    ([["a.jpg", 1, 2, "nan", ""]], None, r"line 2 \(a\.jpg\): alt is not a finite number"),
    ([["a.jpg", 91, 2, 3, ""]], None, r"line 2 \(a\.jpg\): latitude 91.0 is outside"),
    ([["a.jpg", 1, 2, "", ""]], None, "alt is not a number"),
    ([["a.jpg", 1, 2, 3, "soon"]], None, "time 'soon' is neither"),
    ([["", 1, 2, 3, ""]], None, "line 2: empty file name"),
])
def test_manifest_errors(tmp_path, rows, header, message):
    write_jpeg(tmp_path / "a.jpg")
    path = write_csv(tmp_path / "m.csv", rows, header or ("file", "lat", "lon", "alt", "time"))
    with pytest.raises(SkylocError, match=message) as err:
        read_manifest(path)
    assert str(err.value).startswith(str(path))


def test_manifest_rows_without_fix_or_image_are_skipped_and_counted(tmp_path):
    for name in ("a.jpg", "b.jpg", "c.jpg", "d.jpg"):
        write_jpeg(tmp_path / name)
    path = write_csv(tmp_path / "m.csv", [["a.jpg", 1, 2, 3, ""], ["b.jpg", "", "", "", ""], ["gone.jpg", 1, 2, 3, ""],
                                          ["c.jpg", "NaN", "nan", 3, ""], ["d.jpg", 1.5, 2, 3, ""]],
                     ("file", "lat", "lon", "alt", "time"))
    flight = read_manifest(path)
    assert [f.lat for f in flight.frames] == [1.0, 1.5]
    assert [name for name, _ in flight.skipped] == ["b.jpg", "gone.jpg", "c.jpg"]
    assert "line 3: no GPS fix" in flight.skipped[0][1] and "image not found" in flight.skipped[1][1]


def test_manifest_missing_or_empty_file(tmp_path):
    with pytest.raises(SkylocError, match="no such manifest"):
        read_manifest(tmp_path / "none.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(SkylocError, match="empty manifest"):
        read_manifest(tmp_path / "empty.csv")


# --- image folder -----------------------------------------------------------------------------

def test_folder_exif_gps_ordered_by_time_and_no_gps_skipped(tmp_path):
    write_jpeg(tmp_path / "IMG_1.jpg", (41.5, -83.25, 280.5), "2013:06:04 13:37:35")
    write_jpeg(tmp_path / "IMG_2.JPG", (-41.25, 83.5, -12.0), "2013:06:04 13:37:29")
    write_jpeg(tmp_path / "IMG_3.jpeg", None, "2013:06:04 13:37:40")
    write_jpeg(tmp_path / "IMG_4.jpg", (41.6, -83.3, 281.0), "2013:06:04 13:37:41")
    (tmp_path / "notes.txt").write_text("ignored: not an image suffix")
    flight = read_image_folder(tmp_path)
    assert [f.path.name for f in flight.frames] == ["IMG_2.JPG", "IMG_1.jpg", "IMG_4.jpg"]
    first = flight.frames[0]
    assert math.isclose(first.lat, -41.25, abs_tol=1e-7) and math.isclose(first.lon, 83.5, abs_tol=1e-7)
    assert first.alt == -12.0  # GPSAltitudeRef 1: below sea level
    assert first.time == 1370353049.0
    assert flight.altitude_datum == "msl" and flight.source == tmp_path
    assert flight.skipped == [("IMG_3.jpeg", "no GPS position in EXIF or DJI XMP")]


def test_folder_without_times_in_natural_name_order(tmp_path):
    for name in ("f10.jpg", "f9.jpg", "f100.jpg"):
        write_jpeg(tmp_path / name, (10.0, 20.0, 30.0))
    flight = read_image_folder(tmp_path)
    assert [f.path.name for f in flight.frames] == ["f9.jpg", "f10.jpg", "f100.jpg"]
    assert all(f.time is None for f in flight.frames)


def test_folder_skips_corrupt_and_truncated_files(tmp_path):
    good = write_jpeg(tmp_path / "a.jpg", (10.0, 20.0, 30.0), "2020:01:01 00:00:00")
    data = good.read_bytes()
    (tmp_path / "b.jpg").write_bytes(data[: len(data) - 40])
    (tmp_path / "c.jpg").write_text("garbage, not a JPEG")
    (tmp_path / "d.png").write_bytes(b"")
    write_jpeg(tmp_path / "e.jpg", (0.0, 0.0, 0.0))
    write_jpeg(tmp_path / "f.jpg", (95.0, 20.0, 30.0))
    flight = read_image_folder(tmp_path)
    assert [f.path.name for f in flight.frames] == ["a.jpg"]
    reasons = dict(flight.skipped)
    assert reasons["b.jpg"] == "image file is truncated"
    assert reasons["c.jpg"] == reasons["d.png"] == "not a JPEG, PNG or TIFF file"
    assert reasons["e.jpg"] == "GPS position is 0, 0 (no fix)"
    assert "latitude 95.0 is outside" in reasons["f.jpg"]


def test_dji_xmp_relative_altitude(tmp_path):
    write_jpeg(tmp_path / "DJI_0001.JPG", (46.84, -91.99, 198.3), "2016:06:23 16:31:59",
               dji_xmp({"RelativeAltitude": "+39.80", "AbsoluteAltitude": "+198.30"}))
    write_jpeg(tmp_path / "DJI_0002.JPG", (46.85, -91.98, 198.6), "2016:06:23 16:32:06",
               dji_xmp(elements={"RelativeAltitude": "+40.10"}))
    flight = read_image_folder(tmp_path, altitude="relative")
    assert [f.alt for f in flight.frames] == [39.8, 40.1]
    assert flight.altitude_datum == "takeoff"
    assert [f.alt for f in read_image_folder(tmp_path).frames] == [198.3, 198.6]  # EXIF GPSAltitude


def test_relative_altitude_missing_is_an_error(tmp_path):
    write_jpeg(tmp_path / "a.jpg", (46.84, -91.99, 198.3), xmp=dji_xmp({"RelativeAltitude": "+39.8"}))
    write_jpeg(tmp_path / "b.jpg", (46.85, -91.99, 198.3))
    with pytest.raises(SkylocError, match=r"b\.jpg: no DJI RelativeAltitude"):
        read_image_folder(tmp_path, altitude="relative")


def test_dji_xmp_position_when_exif_has_no_gps(tmp_path):
    write_jpeg(tmp_path / "a.jpg", None, "2016:06:23 16:31:59",
               dji_xmp({"GpsLatitude": "46.8426", "GpsLongtitude": "-91.9945", "AbsoluteAltitude": "+198.31"}))
    (frame,) = read_image_folder(tmp_path).frames
    assert (frame.lat, frame.lon, frame.alt) == (46.8426, -91.9945, 198.31)


def test_empty_folder_and_folder_without_gps(tmp_path):
    with pytest.raises(SkylocError, match="no images"):
        read_image_folder(tmp_path)
    write_jpeg(tmp_path / "a.jpg")
    with pytest.raises(SkylocError, match=r"no image with a GPS position \(e\.g\. a\.jpg: no GPS"):
        read_image_folder(tmp_path)


# --- read_flight ------------------------------------------------------------------------------

def test_read_flight_dispatch(tmp_path):
    write_jpeg(tmp_path / "a.jpg", (10.0, 20.0, 30.0))
    write_csv(tmp_path / "m.CSV", [["a.jpg", 1, 2, 3, ""]])
    assert read_flight(tmp_path / "m.CSV").frames[0].lat == 1.0
    assert read_flight(tmp_path).frames[0].lat == 10.0
    with pytest.raises(SkylocError, match="no such file or folder"):
        read_flight(tmp_path / "nowhere")
    with pytest.raises(SkylocError, match=r"a\.jpg: not a \.csv manifest nor a folder"):
        read_flight(tmp_path / "a.jpg")
    with pytest.raises(SkylocError, match="altitude must be one of"):
        read_flight(tmp_path, altitude="baro")
    with pytest.raises(SkylocError, match="applies to image folders"):
        read_flight(tmp_path / "m.CSV", altitude="relative")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SkylocError, match="empty: no images"):
        read_flight(empty)


# --- shared data ------------------------------------------------------------------------------

def _gps_csv(name: str) -> dict[str, dict]:
    path = DATA / name / "gps.csv"
    need_data(path)
    with open(path, newline="") as fh:
        return {row["file"]: row for row in csv.DictReader(fh)}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["seneca", "brighton"])
def test_shared_folders_match_gps_csv(name):
    truth = _gps_csv(name)
    flight = read_flight(DATA / name / "images")
    assert len(flight.frames) == len(truth) and not flight.skipped
    assert flight.altitude_datum == "msl"
    for frame in flight.frames:
        row = truth[frame.path.name]
        assert math.isclose(frame.lat, float(row["lat"]), abs_tol=1e-9)
        assert math.isclose(frame.lon, float(row["lon"]), abs_tol=1e-9)
        assert math.isclose(frame.alt, float(row["alt"]), abs_tol=1e-6)
        assert frame.time == parse_time(row["datetime"])
    times = [f.time for f in flight.frames]
    assert times == sorted(times)


@pytest.mark.slow
def test_shared_relative_altitude():
    truth = _gps_csv("brighton")
    flight = read_flight(DATA / "brighton" / "images", altitude="relative")  # the shared frames carry DJI XMP
    assert flight.altitude_datum == "takeoff"
    assert len(flight.frames) == len(truth) and not flight.skipped
    for frame in flight.frames:
        assert math.isclose(frame.alt, float(truth[frame.path.name]["rel_alt"]), abs_tol=1e-6)
        assert float(truth[frame.path.name]["alt"]) - frame.alt > 150  # ~40 m above take-off, not ~198 m MSL


@pytest.mark.slow
@pytest.mark.parametrize("name", ["seneca", "brighton"])
def test_shared_manifests_agree_with_folder(name):
    folder = {f.path.name: f for f in read_flight(DATA / name / "images").frames}
    train, test = read_flight(DATA / name / "train.csv"), read_flight(DATA / name / "test.csv")
    assert len(train.frames) + len(test.frames) == len(folder)
    order = [f.path.name for f in folder.values()]
    names = [f.path.name for f in train.frames]
    assert [n for n in order if n in set(names)] == names  # manifest order is time order
    for frame in train.frames + test.frames:
        assert frame.path == folder[frame.path.name].path and frame.time == folder[frame.path.name].time
        same = folder[frame.path.name]
        assert geodetic_distance(frame.lat, frame.lon, frame.alt, same.lat, same.lon, same.alt) < 0.01  # metres


def test_sources_give_their_own_heading_for_the_live_hints(tmp_path):
    from skyloc.io.source import FolderSource, ManifestSource

    write_jpeg(tmp_path / "a.jpg", gps=(46.0, 7.0, 500.0), xmp=dji_xmp({"GimbalYawDegree": "-90.5"}))
    write_jpeg(tmp_path / "b.jpg", gps=(46.0001, 7.0, 500.0), xmp=dji_xmp({"FlightYawDegree": "12"}))
    write_jpeg(tmp_path / "c.jpg", gps=(46.0002, 7.0, 500.0))
    folder = [f.heading_deg for f in FolderSource(tmp_path).frames()]
    assert folder[:2] == [269.5, 12.0] and math.isnan(folder[2])
    manifest = write_csv(tmp_path / "m.csv", [["a.jpg", 46.0, 7.0, 500.0, 0, 45.0], ["b.jpg", "", "", "", 1, 90.0],
                                              ["c.jpg", 46.0, 7.0, 500.0, 2, ""]],
                         header=("file", "lat", "lon", "alt", "time", "yaw_deg"))
    headings = [f.heading_deg for f in ManifestSource(manifest).frames()]
    assert headings[:2] == [45.0, 90.0] and math.isnan(headings[2])  # a frame without a fix keeps its heading
    bad = write_csv(tmp_path / "bad.csv", [["a.jpg", 46.0, 7.0, 500.0, 0, "north"]],
                    header=("file", "lat", "lon", "alt", "time", "yaw_deg"))
    with pytest.raises(SkylocError, match="yaw_deg"):
        list(ManifestSource(bad).frames())
