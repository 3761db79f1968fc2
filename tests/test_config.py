"""Typed config: defaults, YAML loading, overrides, misspelt keys rejected, resolved config round trip."""

from __future__ import annotations

import pytest
import yaml

from supportmap.config import Config, dump_config, load_config
from supportmap.datasets.errors import ConfigError


def test_defaults_without_a_file():
    cfg = load_config()
    assert cfg == Config()
    assert cfg.registration.backend == "sift-icp" and cfg.registration.voxel_size == 0.01
    assert cfg.fusion.partial_support_margin == 0.2


def test_yaml_partial_sections_and_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("registration:\n  voxel_size: 0.02\n  backend: kiss-icp\nsegmentation:\nseed: 5\n")
    cfg = load_config(f, registration={"min_inliers": 40}, seed=9)
    assert cfg.registration.voxel_size == 0.02 and cfg.registration.backend == "kiss-icp"
    assert cfg.registration.min_inliers == 40 and cfg.registration.ratio_test == 0.75
    assert cfg.segmentation == Config().segmentation and cfg.seed == 9


def test_misspelt_key_is_an_error(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("registration:\n  voxle_size: 0.02\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: invalid config.*voxle_size"):
        load_config(f)


def test_bad_value_type_and_literal(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("registration:\n  backend: magic\n")
    with pytest.raises(ConfigError, match="backend"):
        load_config(f)


@pytest.mark.parametrize("text, problem", [("- a\n- b\n", "must hold a mapping"), ("a: [1,\n", "not valid YAML")])
def test_bad_yaml_files(tmp_path, text, problem):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=problem):
        load_config(f)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="config file does not exist"):
        load_config(tmp_path / "nope.yaml")


def test_dump_then_load_is_identity(tmp_path):
    cfg = load_config(registration={"voxel_size": 0.03, "colored_icp": True}, seed=4)
    dump_config(cfg, tmp_path / "config.yaml")
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["registration"]["voxel_size"] == 0.03
    assert load_config(tmp_path / "config.yaml") == cfg


def test_registration_section_is_register_sequence_keywords_with_its_defaults():
    import inspect

    from supportmap.registration.sequence import register_sequence

    params = inspect.signature(register_sequence).parameters
    fields = load_config(None).registration.model_dump()
    fields.pop("map_voxel_size")  # the fused map's, not registration's
    assert params["backend"].default == fields.pop("backend")
    for key, value in fields.items():
        assert key in params, f"registration.{key} is not a register_sequence keyword"
        assert params[key].default == value, (key, params[key].default, value)
