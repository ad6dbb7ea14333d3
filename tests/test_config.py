"""Configuration: declared once, validated at load, documented."""

from pathlib import Path

import pytest

from companion.cli import main
from companion.config import Config, config_from_dict, load_config, markdown_reference, parse_override, replace
from companion.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_fit_zed2_lidarlite_ardupilot():
    cfg = load_config(None)
    assert cfg.camera.source == "zed" and cfg.camera.min_depth_m == pytest.approx(0.3)
    assert cfg.rangefinder.source == "lidarlite" and cfg.rangefinder.orientation == "down"
    assert cfg.link.url == "/dev/ttyTHS0,921600" and cfg.link.compid == 196
    assert cfg.obstacle.stale_after_s <= 0.5   # both autopilots give up after 500 ms


def test_file_values_and_overrides(tmp_path):
    f = tmp_path / "companion.toml"
    f.write_text('[link]\nurl = "udpout:127.0.0.1:14550"\n[obstacle]\nmin_distance_cm = 40\n')
    cfg = load_config(f, {"obstacle.min_distance_cm": 50})
    assert cfg.link.url == "udpout:127.0.0.1:14550"
    assert cfg.obstacle.min_distance_cm == 50          # the command line wins over the file


@pytest.mark.parametrize("data, words", [
    ({"obstacle": {"min_distance_cm": 0}}, ["obstacle.min_distance_cm", "0", "1 to 1000"]),
    ({"camera": {"source": "kinect"}}, ["camera.source", "'kinect'", "'zed'"]),
    ({"link": {"compid": 1}}, ["link.compid", "196", "191"]),
    ({"link": {"heartbeat_hz": "fast"}}, ["link.heartbeat_hz", "'fast'", "number"]),
    ({"fusion": {"enabled": 1}}, ["fusion.enabled", "boolean"]),
    ({"obstacle": {"stale_after_s": 0.8}}, ["obstacle.stale_after_s", "0.8"]),
    ({"obstacle": {"nope": 1}}, ["unknown config key", "obstacle.nope"]),
    ({"optics": {}}, ["unknown config section", "optics"]),
    ({"obstacle": {"min_distance_cm": 500, "max_distance_cm": 400}}, ["min_distance_cm", "max_distance_cm"]),
])
def test_bad_values_are_refused_with_key_value_and_allowed(data, words):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    for w in words:
        assert w in str(err.value)


def test_bad_toml_and_missing_file_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\nurl = 3")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(bad)
    with pytest.raises(ConfigError, match="missing.toml"):
        load_config(tmp_path / "missing.toml")


def test_config_is_frozen_and_replace_validates():
    cfg = Config()
    with pytest.raises(Exception):
        cfg.link.compid = 191  # type: ignore[misc]
    assert replace(cfg, link={"compid": 191}).link.compid == 191
    with pytest.raises(ConfigError):
        replace(cfg, link={"compid": 5})


def test_override_parsing():
    assert parse_override("obstacle.min_distance_cm=45") == ("obstacle.min_distance_cm", 45)
    assert parse_override("link.url=udpout:127.0.0.1:14550") == ("link.url", "udpout:127.0.0.1:14550")
    assert parse_override("fusion.enabled=false") == ("fusion.enabled", False)


def test_docs_config_md_is_generated_from_the_declarations():
    text = (ROOT / "docs" / "config.md").read_text()
    assert text == markdown_reference(), "docs/config.md is stale: companion config --markdown > docs/config.md"


def test_cli_user_error_is_one_line_without_traceback(tmp_path, capsys):
    bad = tmp_path / "c.toml"
    bad.write_text("[obstacle]\nmin_distance_cm = 0\n")
    assert main(["config", "--check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "obstacle.min_distance_cm" in err
