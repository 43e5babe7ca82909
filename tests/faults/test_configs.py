"""Faulty configs: alias bombs, deep nesting, duplicate keys, invalid UTF-8, empty files and
camera lists are one-line ConfigErrors naming the file (and the key), within a second."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from da4ad.io.config import (MAX_CONFIG_BYTES, MAX_DEPTH, StrictModel, load_config, load_preset, packaged_config,
                             read_yaml)
from da4ad.io.errors import ConfigError
from da4ad.replay_config import ReplayConfig, load_replay_config
from da4ad.sim.config import load_sim_config
from da4ad.visual_meas.config import load_localizer_config


class Small(StrictModel):
    name: str = "x"
    gain: float = 1.0
    cameras: list[str] = ["front"]


def write(tmp_path: Path, data: str | bytes, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


def billion_laughs(levels: int = 9) -> str:
    """The classic nested-alias bomb: 9 levels of 9 aliases stand for 9^9 (387 million) strings."""
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def one_line_error(fn, *args, **kwargs) -> str:
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg, msg
    return msg


def test_alias_bomb_is_refused_within_a_second(tmp_path):
    text = billion_laughs()
    assert len(text.encode()) < 500  # the 490-byte bomb is of this size
    path = write(tmp_path, text)
    t0 = time.perf_counter()
    msg = one_line_error(load_config, Small, path)
    assert time.perf_counter() - t0 < 1.0
    assert str(path) in msg and "alias" in msg


def test_shared_aliases_below_the_limit_still_load(tmp_path):
    """Aliases themselves are YAML: a base mapping merged in twice, a list reused, load as before."""
    text = ("base: &b {gain: 2.0}\nsub: {<<: *b, name: y}\nlist: &l [1, 2, 3]\nagain: *l\n")
    data = read_yaml(write(tmp_path, text))
    assert data["sub"] == {"gain": 2.0, "name": "y"} and data["again"] == [1, 2, 3]
    # a merge key overridden by an explicit key is YAML's merge, not a duplicate
    assert read_yaml(write(tmp_path, "b: &b {gain: 2.0}\ns: {<<: *b, gain: 3.0}\n"))["s"]["gain"] == 3.0


def test_recursive_alias_and_deep_nesting(tmp_path):
    msg = one_line_error(read_yaml, write(tmp_path, "a: &a [1, *a]\n"))
    assert "c.yaml" in msg and "own anchor" in msg
    deep = "x: " + "[" * (MAX_DEPTH + 5) + "]" * (MAX_DEPTH + 5) + "\n"
    assert "deeper than" in one_line_error(read_yaml, write(tmp_path, deep))
    # as deep as the size cap allows, flow and block: refused while scanning (PyYAML alone takes
    # time quadratic in the depth, then recurses past Python's limit)
    for deeper in ("x: " + "[" * (MAX_CONFIG_BYTES // 2 - 8) + "]" * (MAX_CONFIG_BYTES // 2 - 8) + "\n",
                   "- " * (MAX_CONFIG_BYTES // 2 - 4) + "x\n",
                   "".join(" " * i + f"k{i}:\n" for i in range(400)) + " " * 400 + "v\n"):
        t0 = time.perf_counter()
        assert "deeper than" in one_line_error(read_yaml, write(tmp_path, deeper))
        assert time.perf_counter() - t0 < 1.0


def test_too_many_values_without_aliases(tmp_path, monkeypatch):
    import da4ad.io.config as config

    monkeypatch.setattr(config, "MAX_EXPANDED_NODES", 1000)
    msg = one_line_error(read_yaml, write(tmp_path, "x: [" + ", ".join(["1"] * 1200) + "]\n"))
    assert "holds more than 1000 values, too many for a config" in msg and "alias" not in msg
    assert read_yaml(write(tmp_path, "x: [" + ", ".join(["1"] * 900) + "]\n"))["x"] == [1] * 900


def test_oversized_file(tmp_path):
    path = write(tmp_path, "a: 1\n" + "#" * MAX_CONFIG_BYTES + "\n")
    assert "larger than" in one_line_error(read_yaml, path)


@pytest.mark.parametrize("text, key, lines", [
    ("name: a\ngain: 2.0\nname: b\n", "'name'", "line 1 and line 3"),
    ("outer:\n  gain: 1.0\n  gain: 2.0\n", "'gain'", "line 2 and line 3"),
    ("{gain: 1, gain: 1}\n", "'gain'", "line 1 and line 1"),
])
def test_duplicate_keys_name_the_file_and_the_key(tmp_path, text, key, lines):
    msg = one_line_error(read_yaml, write(tmp_path, text))
    assert "c.yaml" in msg and key in msg and lines in msg and "twice" in msg


def test_invalid_utf8_names_the_byte_offset(tmp_path):
    data = b"name: ok\ngain: 1.0  # caf\xe9\n"
    path = write(tmp_path, data)
    msg = one_line_error(read_yaml, path)
    assert data.index(b"\xe9") == 25 and f"{path}: not valid UTF-8 at byte 25" in msg


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n", "---\n"])
def test_empty_config_is_an_error_unless_allowed(tmp_path, text):
    path = write(tmp_path, text)
    assert "empty config" in one_line_error(load_config, Small, path)
    assert load_config(Small, path, allow_empty=True) == Small()
    assert load_config(Small, write(tmp_path, "{}\n", "braces.yaml")) == Small()  # explicit: defaults


def test_only_a_packaged_preset_may_be_empty(tmp_path):
    """Presets hold only their deviations from the models' defaults (replay/default.yaml holds
    none): empty, they load as the defaults, named or not; an empty file of the user's is an error."""
    preset = packaged_config("replay/default.yaml")
    assert read_yaml(preset, allow_empty=True) == {}  # the premise: this preset is empty
    assert load_preset(Small, None, "replay/default.yaml") == Small()
    assert load_preset(Small, preset, "sim/default.yaml", {"gain": 2.0}) == Small(gain=2.0)
    mine = write(tmp_path, "# nothing set yet\n", "mine.yaml")
    assert f"{mine}: empty config" in one_line_error(load_preset, Small, mine, "replay/default.yaml")
    for loader in (load_replay_config, load_sim_config, load_localizer_config):
        assert f"{mine}: empty config" in one_line_error(loader, mine)
    assert load_replay_config(preset) == load_replay_config()  # a user may name an empty preset


@pytest.mark.parametrize("text, match", [
    ("cameras: []\n", r"c\.yaml: cameras: empty camera list"),
    ("cameras: [" + ", ".join(["front"] * 9) + "]\n", r"c\.yaml: cameras: camera 'front' listed 9 times"),
    ("cameras: [front, left, front]\n", r"c\.yaml: cameras: camera 'front' listed 2 times"),
])
def test_camera_lists_of_the_replay_config(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_replay_config(write(tmp_path, text))


def test_camera_lists_everywhere(tmp_path):
    """The sim config's camera mappings, its named sets and defaults, the localizer's list and a
    command line's override are all checked."""
    sim = write(tmp_path, "cameras:\n  - {name: front, width: 64, height: 32, fx: 40.0, fy: 40.0}\n"
                          "  - {name: front, width: 64, height: 32, fx: 40.0, fy: 40.0}\n"
                          "trials: [{name: t, condition: noon}]\n", "sim.yaml")
    assert "sim.yaml: cameras: camera 'front' listed 2 times" in one_line_error(load_sim_config, sim)
    sim_set = write(tmp_path, "cameras:\n  - {name: front, width: 64, height: 32, fx: 40.0, fy: 40.0}\n"
                              "camera_sets: {rig: [front, front]}\ntrials: [{name: t, condition: noon}]\n",
                    "sim_set.yaml")
    assert "camera_sets.rig: camera 'front'" in one_line_error(load_sim_config, sim_set)
    assert "default_cameras: empty" in one_line_error(load_sim_config, None, {"default_cameras": []})
    loc = write(tmp_path, "cameras: []\n", "loc.yaml")
    assert "loc.yaml: cameras: empty camera list" in one_line_error(load_localizer_config, loc)
    msg = one_line_error(load_replay_config, None, {"cameras": ["front", "front"]})
    assert "replay/default.yaml: cameras: camera 'front' listed 2 times" in msg
    # the shipped configs pass
    assert load_replay_config().cameras == ["front"] and isinstance(load_replay_config(), ReplayConfig)
    assert len(load_sim_config().cameras) >= 1


@pytest.mark.parametrize("text", [
    "when: 2026-13-45\n",          # a date the constructor cannot build
    "n: " + "9" * 5000 + "\n",      # an integer past Python's digit limit
    "x: !!binary 'not base64!'\n",
    "? [a, b]\n: 1\n",              # an unhashable key
    "x: \x07\n",                    # a control character YAML forbids
])
def test_odd_scalars_are_config_errors(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(Small, path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
