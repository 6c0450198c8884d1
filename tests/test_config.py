import pytest

from scanmap.config import Config, load_config
from scanmap.errors import ConfigError


def test_defaults_and_overrides(tmp_path):
    cfg = load_config()
    assert isinstance(cfg, Config)
    p = tmp_path / "c.toml"
    p.write_text("[fusion]\nvoxel_size = 0.02\n[simulator]\nfaults = 'none'\n")
    cfg = load_config(p, overrides={"fusion": {"min_frames": 3}})
    assert cfg.fusion.voxel_size == 0.02 and cfg.fusion.min_frames == 3
    assert cfg.simulator.faults == "none"
    # an int where a float is expected is fine; the section's other defaults stay
    assert load_config(overrides={"fusion": {"voxel_size": 1}}).fusion.voxel_size == 1.0


@pytest.mark.parametrize("text, message", [
    ("[fusion]\nvoxel_sise = 0.02\n", "fusion.voxel_sise"),
    ("[fusoin]\nvoxel_size = 0.02\n", "fusoin"),
    ("[fusion]\nvoxel_size = 'big'\n", "must be a number"),
    ("[simulator]\nfaults = 'some'\n", "must be one of"),
    ("[fusion\n", "not valid TOML"),
])
def test_bad_config_names_the_key(tmp_path, text, message):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(p)


def test_missing_file():
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("/nonexistent/scanmap.toml")
