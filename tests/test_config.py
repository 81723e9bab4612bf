import pytest
import yaml

from rosejax.config import defaults, load_config, save_config
from rosejax.errors import InputError
from rosejax.pipeline.driver import step_params, validate_config


def test_defaults_reach_the_step_parameters():
    d = defaults()
    validate_config(d)
    sp, rp = step_params(d)
    assert sp.tracking.levels == tuple(d["tracking"]["levels"]) and sp.tracking.iters == tuple(d["tracking"]["iters"])
    assert sp.tracking.tau_sil == d["tracking"]["tau_sil"] and sp.w_depth == d["mapping"]["w_depth"]
    assert sp.seed_stride == d["mapping"]["seed_stride"] and rp.refine_poses == d["refine"]["poses"]
    changed = load_config(None, ["mapping.seed_stride=3", "refine.poses=true"])
    sp2, rp2 = step_params(changed)
    assert sp2.seed_stride == 3 and rp2.refine_poses


@pytest.mark.parametrize("override, key", [("keyframes.ring_size=1", "keyframes.ring_size"),
                                           ("tracking.lr_rotation=5.0", "tracking.lr_rotation"),
                                           ("prior.depth=lidar", "prior.depth"),
                                           ("data.size=[0,240]", "data.size")])
def test_absurd_values_are_named(override, key):
    with pytest.raises(InputError, match=key):
        validate_config(load_config(None, [override]))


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
