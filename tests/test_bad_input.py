"""A new user's mistakes, command by command: each is one line on stderr naming the file and the problem, exit code 2,
checked where the input is read (docs/usage.md, "When something is wrong")."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from skyloc.cli import main

from conftest import write_line_flight

HEADER = "file,lat,lon,alt,time\n"


def one_line_error(capsys, argv: list[str], *parts: str) -> str:
    """Run the CLI; assert exit code 2 and one line on stderr holding every part (the file, the problem)."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.startswith("skyloc: error:") and "\n" not in err and "Traceback" not in err, err
    for part in parts:
        assert part in err, err
    return err


@pytest.fixture(scope="module")
def learnt(tmp_path_factory) -> tuple[Path, Path]:
    """A map learnt by `skyloc learn` from a 300 m line (3 sub-maps), and its test flight."""
    folder = tmp_path_factory.mktemp("learnt")
    train = write_line_flight(folder, [10.0 * i for i in range(30)], "train.csv")
    test = write_line_flight(folder, [10.0 * i + 5 for i in range(0, 29, 4)], "test.csv")
    assert main(["learn", str(train), "--map", str(folder / "m"), "--quiet"]) == 0
    return folder / "m", test


@pytest.fixture
def a_map(learnt, tmp_path) -> Path:
    """A copy of the learnt map to damage."""
    return Path(shutil.copytree(learnt[0], tmp_path / "m"))


def frames(tmp_path: Path, n: int = 3) -> list[str]:
    """Rows of a good manifest over n real images in tmp_path/images (a line flown east)."""
    write_line_flight(tmp_path, [10.0 * i for i in range(n)], "good.csv")
    return (tmp_path / "good.csv").read_text().splitlines()[1:]


@pytest.mark.parametrize("write, problem", [
    (lambda rows: "file,lat,alt\n" + "\n".join(r.split(",", 3)[0] + ",46,500" for r in rows), "lacks column(s) lon"),
    (lambda rows: HEADER + rows[0] + "\n" + rows[1].replace(rows[1].split(",")[1], "north", 1), "lat is not a number"),
    (lambda rows: HEADER + "\n".join(f"{r.split(',')[0]},-91.99,46.84,200,{i}" for i, r in enumerate(rows)),
     "lat and lon columns swapped"),
    (lambda rows: HEADER + rows[0].replace(rows[0].split(",")[1], "146.5", 1), "latitude 146.5 is outside"),
    (lambda rows: "\n".join(r.replace(",", ";") for r in [HEADER.strip(), *rows]), "separated by ';'"),
    (lambda rows: HEADER + "\n".join(f"{r.split(',')[0]},0,0,200,{i}" for i, r in enumerate(rows)),
     "no GPS fix (lat, lon 0, 0)"),
    (lambda rows: "", "empty manifest"),
    (lambda rows: HEADER, "a header but no rows"),
    (lambda rows: HEADER + "\n".join(rows + rows[:1]), "the same image as line 2"),
    (lambda rows: HEADER + "\n".join(r.replace("good_", "gone_") for r in rows), "image not found"),
    (lambda rows: HEADER + rows[0].replace(rows[0].rsplit(",", 1)[1], "yesterday"), "time 'yesterday'"),
])
def test_bad_manifest(tmp_path, capsys, write, problem):
    (tmp_path / "flight.csv").write_text(write(frames(tmp_path)))
    one_line_error(capsys, ["learn", str(tmp_path / "flight.csv"), "--map", str(tmp_path / "m"), "--quiet"],
                   "flight.csv", problem)
    assert not (tmp_path / "m" / "manifest.json").exists()


def test_fly_checks_the_whole_manifest_before_the_first_frame(tmp_path, capsys):
    rows = frames(tmp_path, 4)
    rows[3] = rows[3].replace(rows[3].split(",")[1], "north", 1)
    (tmp_path / "flight.csv").write_text(HEADER + "\n".join(rows))
    one_line_error(capsys, ["fly", str(tmp_path / "flight.csv"), "--map", str(tmp_path / "m"), "--speed", "max",
                            "--quiet"], "flight.csv", "line 5", "lat is not a number")
    assert not (tmp_path / "m.fly" / "positions.csv").exists()


@pytest.mark.parametrize("option, value", [("--max-speed", "-1"), ("--gps-timeout", "0"), ("--regain-fixes", "0"),
                                           ("--max-sigma", "-1"), ("--max-coast", "0"), ("--fps", "0")])
def test_fly_option_out_of_range(tmp_path, capsys, option, value):
    one_line_error(capsys, ["fly", str(tmp_path / "x.csv"), "--map", str(tmp_path / "m"), option, value],
                   option, "must be positive")


def test_learn_option_out_of_range(tmp_path, capsys):
    one_line_error(capsys, ["learn", str(tmp_path / "x.csv"), "--map", str(tmp_path / "m"), "--submap-length", "-5"],
                   "command line's submap.length_m = -5.0", "length_m > 0")


def test_folder_without_gps(tmp_path, capsys):
    frames(tmp_path)  # images without EXIF
    one_line_error(capsys, ["learn", str(tmp_path / "images"), "--map", str(tmp_path / "m"), "--quiet"],
                   str(tmp_path / "images"), "no image with a GPS position")


@pytest.mark.parametrize("spoil, problem", [
    (lambda p: p.write_bytes(p.read_bytes()[:len(p.read_bytes()) // 2]), "truncated"),
    (lambda p: p.write_text("not a picture"), "not an image"),
    (lambda p: p.write_bytes(b""), "file is empty (0 bytes)"),
    (lambda p: p.unlink(), "no such file"),
    (lambda p: (p.unlink(), p.mkdir()), "a folder, not an image file"),
])
def test_bad_image_to_localise(learnt, tmp_path, capsys, spoil, problem):
    image = tmp_path / "frame.jpg"
    shutil.copy(sorted((learnt[0].parent / "images").glob("test_*.jpg"))[0], image)
    spoil(image)
    one_line_error(capsys, ["localise", str(learnt[0]), str(image), "--quiet"], "frame.jpg", problem)


def test_odd_but_good_images_still_localise(learnt, tmp_path, capsys):
    """A 16-bit and a 1-channel TIFF, and a frame of another size, are good input."""
    rgb = cv2.imread(str(sorted((learnt[0].parent / "images").glob("test_*.jpg"))[1]))
    cv2.imwrite(str(tmp_path / "deep.tif"), rgb.astype(np.uint16) * 256)
    cv2.imwrite(str(tmp_path / "grey.tif"), cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(tmp_path / "small.jpg"), cv2.resize(rgb, (96, 96)))
    out = tmp_path / "where.csv"
    assert main(["localise", str(learnt[0]), *(str(tmp_path / n) for n in ("deep.tif", "grey.tif", "small.jpg")),
                 "--csv", str(out), "--quiet"]) == 0
    assert len(out.read_text().splitlines()) == 4


def _edit_manifest(m: Path, change) -> None:
    data = json.loads((m / "manifest.json").read_text())
    change(data)
    (m / "manifest.json").write_text(json.dumps(data))


def _first_submap(m: Path) -> Path:
    return m / json.loads((m / "manifest.json").read_text())["submaps"][1]["file"]


@pytest.mark.parametrize("command", ["localise", "evaluate"])
@pytest.mark.parametrize("damage, names, problem", [
    (lambda m: _first_submap(m).write_bytes(_first_submap(m).read_bytes()[:2000]), ".npz", "does not match its manifest"),
    (lambda m: _first_submap(m).unlink(), ".npz", "sub-map file named in manifest.json is missing"),
    (lambda m: (m / "manifest.json").write_text("hello"), "manifest.json", "not valid JSON"),
    (lambda m: _edit_manifest(m, lambda d: d.update(submaps="nonsense")), "manifest.json", "malformed fields"),
    (lambda m: _edit_manifest(m, lambda d: d["anchor"].update(lat="north")), "manifest.json", "anchor must hold numbers"),
    (lambda m: _edit_manifest(m, lambda d: d["config"]["submap"].update(length_m=-5)), "manifest.json", "length_m > 0"),
    (lambda m: (shutil.rmtree(m), m.write_text("x")), "m", "a file, not a map"),
])
def test_damaged_map(learnt, a_map, capsys, command, damage, names, problem):
    """A damaged map is named, not blamed on the frames: evaluate does not say 'no test frame could be read'."""
    damage(a_map)
    test = learnt[1]
    argv = ["localise", str(a_map), *map(str, sorted((test.parent / "images").glob("test_*.jpg")))] \
        if command == "localise" else ["evaluate", str(a_map), str(test)]
    one_line_error(capsys, [*argv, "--quiet"], names, problem)


def test_evaluate_a_flight_of_broken_images(learnt, tmp_path, capsys):
    rows = frames(tmp_path, 2)
    for row in rows:
        (tmp_path / "images" / row.split(",")[0]).write_text("not a picture")
    (tmp_path / "test.csv").write_text(HEADER + "\n".join(rows))
    one_line_error(capsys, ["evaluate", str(learnt[0]), str(tmp_path / "test.csv"), "--quiet"], "test.csv",
                   "no test frame could be read", "good_0001.jpg: not an image")


@pytest.mark.parametrize("target, problem", [("flight.csv", "a file, not a map"),
                                             ("images", "a flight's folder (it holds good_0000.jpg), not a map")])
def test_learn_onto_the_flight(tmp_path, capsys, target, problem):
    rows = frames(tmp_path)
    (tmp_path / "flight.csv").write_text(HEADER + "\n".join(rows))
    one_line_error(capsys, ["learn", str(tmp_path / "flight.csv"), "--map", str(tmp_path / target)], target, problem)
    assert not (tmp_path / "images" / "manifest.json").exists()


def test_append_with_other_settings(learnt, a_map, tmp_path, capsys):
    (tmp_path / "c.toml").write_text("[descriptor]\nlearn_rotations = [0]\n")
    err = one_line_error(capsys, ["learn", str(learnt[1]), "--map", str(a_map), "--config", str(tmp_path / "c.toml"),
                                  "--quiet"], str(a_map), "descriptor.learn_rotations = (0, 90, 180, 270), not (0,)")
    assert "estimator" not in err  # only what differs


@pytest.mark.parametrize("toml, problem", [
    ("[submap]\nlenght_m = 50\n", "unknown key submap.lenght_m"),
    ("[submap]\nlength_m = 'fifty'\n", "submap.length_m must be a number, not 'fifty'"),
    ("[estimator]\nrefine = 'yes'\n", "estimator.refine must be true or false"),
    ("[submap]\nmin_frames = 2.5\n", "submap.min_frames must be an integer"),
    ("[submap]\nlength_m = -3\n", "length_m > 0"),
    ("[submap\n", "not valid TOML"),
    (None, "a folder, not a TOML config file"),
])
def test_bad_config(tmp_path, capsys, toml, problem):
    config = tmp_path / "c.toml"
    config.mkdir() if toml is None else config.write_text(toml)
    one_line_error(capsys, ["learn", str(tmp_path / "none.csv"), "--map", str(tmp_path / "m"), "--config",
                            str(config)], "c.toml", problem)


@pytest.mark.parametrize("argv, names", [
    (["learn", "{t}/nope.csv", "--map", "{t}/m"], "nope.csv"),
    (["learn", "{t}/x.csv", "--map", "{t}/m", "--config", "{t}/nope.toml"], "nope.toml"),
    (["localise", "{t}/nope.map", "{t}/x.jpg"], "nope.map"),
    (["evaluate", "{t}/nope.map", "{t}/x.csv"], "nope.map"),
    (["fly", "{t}/nope.csv", "--map", "{t}/m"], "nope.csv"),
    (["prior", "{t}/nope.tif", "--map", "{t}/m"], "nope.tif"),
    (["simulate", "{t}/nope.tif", "--out", "{t}/o"], "nope.tif"),
    (["benchmark", "{t}/nope.csv", "{t}/nope2.csv"], "nope.csv"),
])
def test_a_path_that_is_not_there(tmp_path, capsys, argv, names):
    one_line_error(capsys, [a.format(t=tmp_path) for a in argv], names)


@pytest.mark.parametrize("option", ["--csv", "--json", "--plot"])
def test_an_output_that_cannot_be_written_fails_before_the_work(learnt, tmp_path, capsys, option):
    (tmp_path / "afile").write_text("")
    test = learnt[1]
    argv = ["localise", str(learnt[0]), str(next((test.parent / "images").glob("test_*.jpg")))] \
        if option == "--csv" else ["evaluate", str(learnt[0]), str(test)]
    one_line_error(capsys, [*argv, option, str(tmp_path / "afile" / "out"), "--quiet"], "afile",
                   f"cannot write {option} there", "is a file, not a folder")
    one_line_error(capsys, [*argv, option, str(tmp_path), "--quiet"], str(tmp_path), f"{option} names a folder")


@pytest.mark.parametrize("argv", [["demo", "--out", "{f}"], ["fly", "{t}/x.csv", "--map", "{t}/m", "--out", "{f}"],
                                  ["simulate", "{t}/x.tif", "--out", "{f}"]])
def test_an_output_folder_that_is_a_file(tmp_path, capsys, argv):
    (tmp_path / "afile").write_text("")
    if "fly" in argv:
        (tmp_path / "x.csv").write_text(HEADER + "\n".join(frames(tmp_path)))
    if "simulate" in argv:
        (tmp_path / "x.tif").write_text("")
    one_line_error(capsys, [a.format(t=tmp_path, f=tmp_path / "afile") for a in argv], "afile",
                   "--out names a file, not a folder")


def test_benchmark_checks_its_flights_before_any_run(tmp_path, capsys):
    (tmp_path / "train.csv").write_text(HEADER + "\n".join(frames(tmp_path)))
    (tmp_path / "test.csv").write_text(HEADER)
    one_line_error(capsys, ["benchmark", str(tmp_path), "--out", str(tmp_path / "b"), "--quiet"], "test.csv",
                   "a header but no rows")
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("dem", [False, True])
def test_prior_raster_not_georeferenced(tmp_path, capsys, dem):
    import rasterio
    from rasterio.transform import from_origin

    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), np.full((64, 64, 3), 120, np.uint8))
    ortho = tmp_path / "ortho.tif"
    with rasterio.open(ortho, "w", driver="GTiff", width=256, height=256, count=3, dtype="uint8", crs="EPSG:3857",
                       transform=from_origin(780000.0, 5800000.0, 1.0, 1.0)) as out:
        out.write(np.random.default_rng(0).integers(0, 255, (3, 256, 256), dtype=np.uint8))
    argv = ["prior", str(ortho), "--map", str(tmp_path / "m"), "--altitude", "20", "--dem", str(plain)] if dem \
        else ["prior", str(plain), "--map", str(tmp_path / "m")]
    one_line_error(capsys, [*argv, "--quiet"], "plain.png", "no coordinate reference system")
    assert not (tmp_path / "m").exists()
