import pytest
import yaml

from rosejax.config import defaults, load_config, save_config
from rosejax.errors import InputError
from rosejax.mapping import MappingConfig
from rosejax.tracking import TrackingConfig


def test_defaults_match_the_dataclasses():
    d = defaults()
    t = TrackingConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["tracking"].items()})
    assert t == TrackingConfig()
    assert MappingConfig(**d["mapping"]) == MappingConfig()


def test_inherit_from_and_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("tracking:\n  tau_sil: 0.7\n  w_depth: 0.3\n")
    (tmp_path / "run.yaml").write_text("inherit_from: base.yaml\ntracking:\n  w_depth: 0.5\n")
    cfg = load_config(tmp_path / "run.yaml", ["tracking.iters=[5, 5]", "data.size=[160,120]"])
    assert cfg["tracking"]["tau_sil"] == 0.7 and cfg["tracking"]["w_depth"] == 0.5
    assert cfg["tracking"]["iters"] == [5, 5] and cfg["data"]["size"] == [160, 120]
    save_config(cfg, tmp_path / "resolved.yaml")
    assert yaml.safe_load((tmp_path / "resolved.yaml").read_text()) == cfg


def test_bad_configs_name_the_file_and_key(tmp_path):
    (tmp_path / "typo.yaml").write_text("tracking:\n  tau_sill: 0.7\n")
    with pytest.raises(InputError, match="typo.yaml.*unknown key 'tau_sill'"):
        load_config(tmp_path / "typo.yaml")
    (tmp_path / "a.yaml").write_text("inherit_from: b.yaml\n")
    (tmp_path / "b.yaml").write_text("inherit_from: a.yaml\n")
    with pytest.raises(InputError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(InputError, match="expected a number"):
        load_config(None, ["tracking.tau_sil=high"])
    with pytest.raises(InputError, match="expected key=value"):
        load_config(None, ["tracking.tau_sil"])
    with pytest.raises(InputError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
