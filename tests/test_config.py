"""One typed configuration: the defaults file, presets, and settings errors."""
import dataclasses

import pytest

from vat.config import Config, configs_dir, default_yaml, load_config, presets, scene_path
from vat.errors import VatError

from conftest import REPO


def test_default_yaml_is_the_dataclass_defaults():
    """configs/default.yaml is written from the dataclasses (python -m vat.config) and says
    the same: regenerate it when a default changes."""
    assert (REPO / "configs" / "default.yaml").read_text() == default_yaml()
    assert load_config("default").to_dict() == Config().to_dict()


def test_every_setting_has_a_docstring():
    text = default_yaml()
    for sec in dataclasses.fields(Config):
        for f in dataclasses.fields(sec.default_factory):
            line = next(i for i, ln in enumerate(text.splitlines()) if ln.startswith(f"  {f.name}:"))
            assert text.splitlines()[line - 1].startswith("  # "), f"{sec.name}.{f.name} has no docstring"


def test_presets_and_scenes_resolve_by_name():
    assert {"default", "sort"} <= set(presets())
    cfg = load_config("sort")
    assert (cfg.track.tracker, cfg.track.max_age) == ("sort", 1)
    assert scene_path("tiny") == configs_dir() / "scenes" / "tiny.yaml"
    with pytest.raises(VatError, match="scene not found"):
        scene_path("no_such_scene")


@pytest.mark.parametrize("text, message", [
    ("- a\n- b\n", "not a list"),
    ("nope: {x: 1}\n", "unknown config section 'nope'"),
    ("track: 3\n", "section 'track' must be a mapping"),
    ("track: {max_age: many}\n", "must be int"),
])
def test_bad_presets_are_one_line_errors(tmp_path, text, message):
    p = tmp_path / "preset.yaml"
    p.write_text(text)
    with pytest.raises(VatError, match=message):
        load_config(p)


@pytest.mark.parametrize("item, message", [
    ("to_dict.x=1", "unknown config section 'to_dict'"),
    ("track=1", "expected section.key=value"),
    ("track.nope=1", "unknown setting 'track.nope'"),
])
def test_bad_overrides(item, message):
    with pytest.raises(VatError, match=message):
        load_config(overrides=[item])
