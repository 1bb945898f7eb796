from pathlib import Path

import pytest
import yaml

from dell_rl.modules import MODEL_SIZES, ModelConfig, load_model_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("size", sorted(MODEL_SIZES))
def test_yaml_model_section_matches_preset(size):
    cfg = load_model_config(CONFIGS / f"{size}.yaml")
    assert cfg == ModelConfig.from_size(size)
    assert cfg.size == size


def test_paper_size_matches_the_paper():
    cfg = ModelConfig.from_size("paper")
    assert cfg.dim == 256 and cfg.fused_dim == 11 * 256 == 2816


def test_unknown_key_lists_valid_ones():
    with pytest.raises(ValueError, match="unknown key.*dimm.*valid keys: architecture, dim"):
        load_model_config({"model": {"dimm": 3}})


def test_other_sections_are_ignored_and_overrides_apply(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"env": {"x": 1}, "model": {"size": "tiny", "ffem": False}}))
    cfg = load_model_config(path, top_k=2)
    assert cfg.dim == 32 and not cfg.ffem and cfg.top_k == 2


def test_bad_configs_have_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no top-level 'model:'"):
        load_model_config({"env": {}})
    with pytest.raises(FileNotFoundError, match="not found"):
        load_model_config(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="must divide"):
        ModelConfig.from_size("tiny", decoder_heads=3)
    with pytest.raises(ValueError, match="architecture"):
        ModelConfig.from_size("tiny", architecture="tfpp")
    with pytest.raises(ValueError, match="target_temperature must be 'fixed' or 'spread'"):
        ModelConfig.from_size("tiny", target_temperature="soft")
    with pytest.raises(ValueError, match="unknown model size"):
        ModelConfig.from_size("huge")


def test_round_trip():
    cfg = ModelConfig.from_size("default", tfem=False)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.replace(dim=64).dim == 64
