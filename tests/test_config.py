"""Scenario YAML loading and validation."""

import pytest

from mulsa_drake.config import ConfigError, Scenario, dump_scenario, load_scenario


def test_defaults_round_trip_through_yaml(tmp_path):
    sc = Scenario()
    path = tmp_path / "s.yaml"
    path.write_text(dump_scenario(sc))
    loaded = load_scenario(path)
    assert loaded == sc


def test_partial_yaml_keeps_defaults():
    sc = load_scenario(data="packing:\n  base: left_flat\ncamera:\n  fps: 60\n")
    assert sc.packing.base == "left_flat" and sc.camera.fps == 60
    assert sc.camera.width == 320 and sc.plant.time_step == Scenario().plant.time_step


@pytest.mark.parametrize("text, fragment", [
    ("packing:\n  bsae: left_flat\n", "unknown key packing.'bsae'"),
    ("foo: 1\n", "unknown key 'foo'"),
    ("packing:\n  base: square\n", "unknown packing base 'square'"),
    ("packing: [1, 2\n", "malformed YAML"),
    ("plant:\n  time_step: 0.01\n", "200 Hz"),
    ("camera:\n  width: 0\n", "resolution"),
])
def test_bad_yaml_is_rejected_with_a_clear_message(text, fragment):
    with pytest.raises(ConfigError, match=None) as e:
        load_scenario(data=text)
    assert fragment in str(e.value)
    if "unknown key" in fragment:
        assert "allowed keys" in str(e.value)


def test_shipped_diagram_yaml_files_load():
    from pathlib import Path

    files = sorted((Path(__file__).parent.parent / "diagrams").glob("*.yaml"))
    assert files, "diagrams/ must hold example scenarios"
    for f in files:
        load_scenario(f)
