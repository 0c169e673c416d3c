from pathlib import Path

import pytest

from skyloc.config import Config
from skyloc.configure import load_config, validate
from skyloc.errors import SkylocError


def test_defaults_are_the_papers():
    c = Config()
    assert c.estimator.kind == "svr" and c.estimator.C == 100.0
    assert c.descriptor.histogram_bins == (8, 12, 3) and c.submap.keyframes == 3
    assert c.search.method == "cnn"


def test_toml_overrides_and_round_trip(tmp_path: Path):
    p = tmp_path / "c.toml"
    p.write_text("[submap]\nlength_m = 50\nmin_frames = 3\n[search]\nmethod = 'cnn'\n"
                 "[descriptor]\nhistogram_bins = [12, 16, 3]\n")
    c = load_config(p)
    assert c.submap.length_m == 50.0 and isinstance(c.submap.length_m, float)
    assert c.search.method == "cnn" and c.descriptor.histogram_bins == (12, 16, 3)
    assert Config.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("text, message", [
    ("[submap]\nlenght_m = 5\n", "unknown key submap.lenght_m"),
    ("[search]\nmethod = 'sift'\n", "search.method"),
    ("[submap]\nlength_m = -1\n", "length_m > 0"),
    ("[bogus]\nx = 1\n", "unknown table"),
    ("[descriptor]\nlearn_rotations = [90]\n", "learn_rotations"),
    ("[submap]\nlength_m = '100'\n", "submap.length_m must be a number, not '100'"),  # not a deep TypeError
    ("[descriptor]\nlearn_rotations = 90\n", "learn_rotations must be a list of integers"),
    ("[estimator]\nrefine = 1\n", "estimator.refine must be true or false"),
    ("[estimator]\nverify_k = 2.5\n", "estimator.verify_k must be an integer"),
    ("not toml [", "not valid TOML"),
])
def test_bad_config_names_file_and_problem(tmp_path: Path, text: str, message: str):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SkylocError, match=message) as info:
        load_config(p)
    assert str(info.value).startswith(f"{p}: ")  # the file, then the problem (README: "one line naming the file")


def test_bad_value_from_the_command_line_names_the_config():
    c = Config()
    c.search.method = "sift"
    with pytest.raises(SkylocError, match="^config: search.method"):
        validate(c)


def test_missing_config_file(tmp_path: Path):
    with pytest.raises(SkylocError, match="not found"):
        load_config(tmp_path / "none.toml")


def test_registration_knobs_are_checked_and_papers_preset_is_one_setting_away():
    for part, key, value in (("estimator", "refine_method", "akaze"), ("estimator", "verify_k", 0),
                             ("search", "histogram_rotations", 3)):
        c = Config()
        setattr(getattr(c, part), key, value)
        with pytest.raises(SkylocError):
            validate(c)
    papers = load_config(Path(__file__).resolve().parents[1] / "configs" / "papers.toml")
    assert papers == Config.papers() and not papers.estimator.refine and Config().estimator.refine


def test_the_docs_list_every_setting_with_its_default(tmp_path: Path):
    """docs/config.md's defaults block names every key of every stage and loads into exactly `Config()`: the page a
    user sets skyloc up from cannot drift from the code."""
    import dataclasses
    import tomllib

    text = (Path(__file__).parents[1] / "docs" / "config.md").read_text()
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    listed = tomllib.loads(block)
    stages = {f.name: f.type for f in dataclasses.fields(Config)}
    assert set(listed) == set(stages)
    for name, stage in listed.items():
        fields = {f.name for f in dataclasses.fields(getattr(Config(), name))}
        assert set(stage) <= fields, f"[{name}] lists keys the code does not have: {set(stage) - fields}"
        unlisted = fields - set(stage) - _COMMENTED.get(name, set())
        assert not unlisted, f"[{name}] does not list {unlisted}"
    p = tmp_path / "docs.toml"
    p.write_text(block)
    assert load_config(p) == Config()


_COMMENTED = {"descriptor": {"weights"}}  # listed as a comment: a path to the user's own weights, none by default


def test_a_map_learnt_before_a_default_changed_keeps_the_value_it_was_learnt_with(tmp_path: Path):
    """ORB's keypoints are at their pixel's centre by default now; a map whose manifest stores no
    `refine_orb_centres` was learnt at OpenCV's positions and opens that way (its training keypoints' convention),
    one that stores the value keeps it, and `configs/opencv-orb.toml` is the way before."""
    from skyloc import mapstore
    from skyloc.configure import from_dict
    from skyloc.flight import Anchor

    assert Config().estimator.refine_orb_centres
    root = Path(__file__).parents[1]
    assert not load_config(root / "configs" / "opencv-orb.toml").estimator.refine_orb_centres
    assert not load_config(root / "configs" / "orb.toml").estimator.refine_orb_centres
    for stored, opened in ((None, False), (False, False), (True, True)):
        config = Config().to_dict()
        if stored is None:
            del config["estimator"]["refine_orb_centres"]
        else:
            config["estimator"]["refine_orb_centres"] = stored
        mapstore.write_manifest(tmp_path, mapstore.Manifest(config=config, anchor=Anchor(46.0, -92.0, 200.0),
                                                            altitude_datum="unknown", backbone={"name": "x", "dim": 1}))
        manifest = mapstore.read_manifest(tmp_path)
        assert from_dict(manifest.config).estimator.refine_orb_centres is opened
