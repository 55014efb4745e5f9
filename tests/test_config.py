import pytest
import yaml

from convitac.config import (
    Config,
    build_config,
    config_from_dict,
    load_preset,
    override,
    preset_names,
    update,
)


def test_defaults_and_override_types():
    cfg = build_config(
        overrides={
            "model.fusion": "sws",
            "train.lr": "1e-3",
            "data.image_size": "32",
            "run.progress": "false",
        }
    )
    assert cfg.model.fusion == "sws"
    assert cfg.train.lr == pytest.approx(1e-3)
    assert cfg.data.image_size == 32
    assert cfg.run.progress is False


def test_optional_fields_accept_null():
    cfg = build_config(overrides={"model.token_grid": "2"})
    assert cfg.model.token_grid == 2
    override(cfg, "model.token_grid", "none")
    assert cfg.model.token_grid is None


def test_unknown_key_names_key_and_lists_valid_ones():
    with pytest.raises(ValueError) as e:
        build_config(overrides={"model.fusoin": "add"})
    msg = str(e.value)
    assert "model.fusoin" in msg and "fusion" in msg and "conditioning" in msg


def test_unknown_section_is_an_error():
    with pytest.raises(ValueError, match="unknown config section 'modle'"):
        update(Config(), {"modle": {"name": "x"}})
    with pytest.raises(ValueError, match="unknown config key 'nosuch'"):
        override(Config(), "nosuch", 1)


def test_bad_value_type_is_an_error():
    with pytest.raises(ValueError, match="data.image_size: expected an integer"):
        build_config(overrides={"data.image_size": "big"})
    with pytest.raises(ValueError, match="run.progress: expected true or false"):
        build_config(overrides={"run.progress": "maybe"})


def test_every_shipped_preset_loads():
    names = preset_names()
    assert "demo" in names
    for name in names:
        cfg = build_config(name)
        assert isinstance(cfg, Config)


def test_yaml_file_preset_and_round_trip(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({"model": {"fusion": "add"}, "train": {"epochs": 3}}))
    cfg = build_config(str(f), {"train.epochs": 4})
    assert cfg.model.fusion == "add" and cfg.train.epochs == 4  # override beats preset
    cfg.save(tmp_path / "resolved.yaml")
    again = config_from_dict(yaml.safe_load((tmp_path / "resolved.yaml").read_text()))
    assert again == cfg


def test_missing_preset_message():
    with pytest.raises(FileNotFoundError, match="neither a YAML file nor a shipped preset"):
        load_preset("no_such_preset")


def test_field_comments_feed_the_help():
    from convitac.config import ModelConfig, field_comments

    notes = field_comments(ModelConfig)
    assert "add | concat | sws" in notes["fusion"] and "name" in notes
