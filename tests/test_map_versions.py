"""A map opened by another skyloc: old maps open as they did, and a map this skyloc cannot read as it was written
(a newer format, a setting it does not know) is one clear error naming the file, never a traceback or a misreading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import skyloc
from skyloc import mapstore
from skyloc.cli import main
from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import write_line_flight
from test_cli import one_line_error


@pytest.fixture
def learnt(tmp_path: Path, describer) -> tuple[Path, list[Path]]:
    """A map of a short line learnt by this skyloc, and three test frames between its training frames."""
    train = write_line_flight(tmp_path, [10.0 * i for i in range(16)], "train.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in (2, 7, 12)], "test.csv")
    learn(read_manifest(train), tmp_path / "m", Config(), describer, progress=False)
    return tmp_path / "m", [f.path for f in read_manifest(test).frames]


def rewrite(map_dir: Path, change) -> None:
    path = map_dir / mapstore.MANIFEST
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def positions(map_dir: Path, images: list[Path], describer) -> np.ndarray:
    localiser = Localiser(map_dir, describer)
    return np.array([localiser.localise_file(p).enu for p in images])


def test_the_manifest_records_its_format_and_skyloc_version(learnt):
    data = json.loads((learnt[0] / mapstore.MANIFEST).read_text())
    assert data["version"] == mapstore.VERSION and data["skyloc_version"] == skyloc.__version__


def test_a_map_written_as_earlier_skyloc_wrote_it_opens_and_localises_the_same(learnt, describer):
    """No version recorded, the retired settings at the values whose behaviour is today's, none of the later ones.
    A setting whose default changed since (`mapstore.LEARNT_WITHOUT`: ORB's keypoint positions) is learnt as the
    earlier skyloc did, which a map that stores none of it opens with."""
    first, images = learnt
    config = Config()
    config.estimator.refine_orb_centres = False
    map_dir = first.parent / "earlier"
    learn(read_manifest(first.parent / "train.csv"), map_dir, config, describer, progress=False)
    before = positions(map_dir, images, describer)

    def earlier(data):
        del data["skyloc_version"]
        data["config"]["estimator"]["direction"] = "all"  # removed in ca0f1ef ("own" lost wherever it acted)
        data["config"]["confidence"] |= {"registered_px": 3.0, "similarity_px": 10.0}  # the first σ floors
        for key in ("refine_orb_centres", "refine_upright"):  # settings added since: their defaults apply
            del data["config"]["estimator"][key]
    rewrite(map_dir, earlier)
    try:
        after = positions(map_dir, images, describer)
    except SkylocError as exc:
        pytest.fail(f"a map written as an earlier skyloc wrote it does not open: {exc}")
    np.testing.assert_array_equal(after, before)


def test_a_newer_format_is_one_error_saying_upgrade(learnt, capsys):
    map_dir, images = learnt
    rewrite(map_dir, lambda data: data.update(version=mapstore.VERSION + 1, skyloc_version="9.0"))
    code = main(["localise", str(map_dir), str(images[0]), "--quiet"])
    one_line_error(capsys, code, str(map_dir / mapstore.MANIFEST), "skyloc 9.0", f"map format {mapstore.VERSION + 1}",
                   f"reads map formats up to {max(mapstore.READS)}", "upgrade skyloc")


@pytest.mark.parametrize("writer, todo", [("9.0", "upgrade skyloc to 9.0 or later"),
                                          ("0.0.1", "open it with skyloc 0.0.1, or learn it again"),
                                          (None, "open it with the skyloc that wrote it, or learn it again")])
def test_a_setting_this_skyloc_does_not_know_is_one_error_naming_it(learnt, capsys, writer, todo):
    """From a newer skyloc (upgrade), an older one (a setting removed since) or one that said no version; `learn`
    appending to the map refuses it the same way, before anything is written."""
    map_dir, images = learnt

    def newer(data):
        data["config"]["estimator"]["refine_magic"] = 1.5
        data.pop("skyloc_version")
        if writer is not None:
            data["skyloc_version"] = writer
    rewrite(map_dir, newer)
    manifest = (map_dir / mapstore.MANIFEST).read_text()
    err = one_line_error(capsys, main(["localise", str(map_dir), str(images[0]), "--quiet"]),
                         str(map_dir / mapstore.MANIFEST), "estimator.refine_magic", todo)
    assert "does not know" in err
    train = map_dir.parent / "train.csv"
    one_line_error(capsys, main(["learn", str(train), "--map", str(map_dir), "--quiet"]), "estimator.refine_magic")
    assert (map_dir / mapstore.MANIFEST).read_text() == manifest


def test_a_retired_setting_at_a_value_whose_behaviour_is_gone_is_refused(learnt):
    map_dir, _ = learnt
    rewrite(map_dir, lambda data: data["config"]["estimator"].update(direction="own"))
    with pytest.raises(SkylocError, match=r"estimator\.direction = 'own'"):
        mapstore.read_manifest(map_dir)
    with pytest.raises(SkylocError, match="was removed from skyloc; it now always behaves as 'all'"):
        Config.from_dict({"estimator": {"direction": "own"}}, where="my.toml")
    try:
        assert Config.from_dict({"estimator": {"direction": "all"}}) == Config()
    except SkylocError as exc:
        pytest.fail(f"a retired setting at today's behaviour is refused: {exc}")
