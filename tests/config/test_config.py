import dataclasses
from pathlib import Path

import pytest
import yaml

from rosejax.config import defaults, load_config, save_config
from rosejax.config.__main__ import main as config_main
from rosejax.config.build import mask_config, step_params
from rosejax.config.generate import defaults_path, render_defaults
from rosejax.config.schema import MASKS_DOC, MasksRoundsSettings, Settings, TrackingSettings, field_types
from rosejax.config.validate import validate_config
from rosejax.errors import InputError

ABLATIONS = sorted((Path(__file__).parents[2] / "rosejax" / "config" / "ablation").glob("*.yaml"))


def _same_typed(a, b, where=""):
    """Equal keys, values and types (1 == 1.0 == True in Python: compared by type too)."""
    if isinstance(a, dict) or isinstance(b, dict):
        assert isinstance(a, dict) and isinstance(b, dict), where
        assert list(a) == list(b), (where, sorted(set(a) ^ set(b)))
        for k in a:
            _same_typed(a[k], b[k], f"{where}.{k}" if where else k)
    elif isinstance(a, list) or isinstance(b, list):
        assert isinstance(a, list) and isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same_typed(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


def _masks_ordered(d: dict) -> dict:
    """The schema's dict with the masks keys in the YAML's order (MASKS_DOC)."""
    return {**d, "masks": {k: d["masks"][k] for k in MASKS_DOC}}


def test_default_yaml_is_the_schema():
    """default.yaml's keys, types and values are the schema's, and its text (the comments
    included) is what ``python -m rosejax.config`` writes: they cannot drift apart."""
    _same_typed(defaults(), _masks_ordered(Settings().to_dict()))
    assert defaults_path().read_text() == render_defaults(), "run: python -m rosejax.config"
    assert config_main(["--check"]) == 0
    assert Settings.from_dict(defaults()) == Settings()
    assert set(MASKS_DOC) == set(field_types(type(Settings().masks)))


def test_generated_yaml_reads_back(tmp_path):
    changed = dataclasses.replace(Settings(), tracking=TrackingSettings(levels=(2, 1), iters=(40, 60), tol=1e-7))
    path = tmp_path / "d.yaml"
    assert config_main([str(path)]) == 0 and path.read_text() == render_defaults()
    assert config_main(["--check", str(path)]) == 0
    path.write_text(render_defaults(changed))
    assert Settings.from_dict(yaml.safe_load(path.read_text())) == changed
    assert config_main(["--check", str(path)]) == 1


@pytest.mark.parametrize("cfg, key", [({"tracking": {"levelz": [1]}}, "tracking.levelz"),
                                      ({"bogus": {}}, "bogus"),
                                      ({"features": {"dino": {"size": 1}}}, "features.dino.size"),
                                      ({"masks": {"windw": 1}}, "masks.windw"),
                                      ({"masks_rounds": {"window": 1}}, "masks_rounds.window"),
                                      ({"refine": {"remask_trust_map": True}}, "refine.remask_trust_map"),
                                      ({"refine": {"remask_rigid_factor": 2.0}}, "refine.remask_rigid_factor")])
def test_unknown_keys_are_named(cfg, key):
    with pytest.raises(InputError, match=f"{key}: unknown key"):
        Settings.from_dict(cfg)


@pytest.mark.parametrize("cfg, key", [({"tracking": {"levels": 2}}, "tracking.levels"),
                                      ({"tracking": {"iters": [10, "x"]}}, r"tracking.iters\[1\]"),
                                      ({"data": {"size": [320]}}, "data.size"),
                                      ({"data": {"fps": "fast"}}, "data.fps"),
                                      ({"mapping": {"seed_stride": 2.5}}, "mapping.seed_stride"),
                                      ({"mapping": {"w_sc": True}}, "mapping.w_sc"),
                                      ({"ba": {"enabled": 1}}, "ba.enabled"),
                                      ({"features": {"dino": {"threads": "all"}}}, "features.dino.threads"),
                                      ({"features": {"dino": 3}}, "features.dino"),
                                      ({"masks": {"window": 1.5}}, "masks.window"),
                                      ({"masks_rounds": {"map_photo": "yes"}}, "masks_rounds.map_photo"),
                                      ({"refine": {"views": None}}, "refine.views")])
def test_wrong_types_are_named(cfg, key):
    with pytest.raises(InputError, match=f"config {key} = .*: expected"):
        Settings.from_dict(cfg)


def test_from_dict_types_and_round_trip():
    s = Settings.from_dict({"data": {"size": [160, 120], "fps": 15}, "tracking": {"levels": [2, 1], "iters": [4, 6]},
                            "keyframes": {"flow_px": 8}, "features": {"dino": {"threads": 2}}})
    assert s.data.size == (160, 120) and s.data.fps == 15.0 and type(s.data.fps) is float
    assert s.tracking.levels == (2, 1) and s.keyframes.flow_px == 8.0 and s.features.dino.threads == 2
    assert s.mapping == Settings().mapping  # sections and keys left out keep their defaults
    assert Settings.from_dict(s.to_dict()) == s
    assert Settings.from_dict({"data": {"size": None}}).data.size is None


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


def test_core_defaults_are_the_config_defaults():
    """One source: the core dataclasses' defaults are what the default config builds."""
    from rosejax.backend.refine import RefineParams
    from rosejax.core.step import StepParams
    from rosejax.core.tracking import TrackingConfig

    sp, rp = step_params(defaults())
    assert TrackingConfig() == sp.tracking and StepParams() == sp and RefineParams() == rp
    off, _ = step_params(load_config(None, ["mapping.semantic_consistency=false"]), semantic=True)
    plain, _ = step_params(defaults(), semantic=False)
    assert off.w_sc == 0.0 and off.w_sem == sp.w_sem
    assert plain.w_sem == plain.w_sc == plain.tracking.w_sem == 0.0


def test_rounds_preset_is_the_old_replace():
    """mask_config(cfg, "rounds") equals the online masks with the map-trusting keys on (the
    rounds share the online rigid_factor: 3x was better on both the clean teddy and
    teddy_walker_dev against the refined map, docs/results.md 2026-12-24 evening)."""
    d = defaults()
    online = mask_config(d)
    trust_map = True
    old = dataclasses.replace(online, map_photo=trust_map, backfill_map=trust_map,
                              backfill_extent=trust_map, rest=trust_map)
    assert mask_config(d, "rounds") == old and mask_config(d, "online") == online == Settings().masks
    assert not online.map_photo and online.rigid_factor == 3.0
    # the rounds start from the online masks: a change there reaches both
    cfg = load_config(None, ["masks.window=2", "masks.rigid_factor=4", "masks_rounds.rest=false"])
    rounds = mask_config(cfg, "rounds")
    assert rounds.window == mask_config(cfg).window == 2 and rounds.rigid_factor == 4.0 and not rounds.rest
    with pytest.raises(InputError, match="preset"):
        mask_config(d, "offline")


def test_rounds_keys_are_mask_keys():
    from rosejax.frontend.masks import MaskConfig

    masks = field_types(MaskConfig)
    for name, tp in field_types(MasksRoundsSettings).items():
        assert masks[name] is tp, name


@pytest.mark.parametrize("override, key", [("keyframes.ring_size=1", "keyframes.ring_size"),
                                           ("tracking.lr_rotation=5.0", "tracking.lr_rotation"),
                                           ("prior.depth=lidar", "prior.depth"),
                                           ("data.size=[0,240]", "data.size"),
                                           ("masks.e_th_px=-1", "masks.e_th_px"),
                                           ("masks.flow_preset=slow", "masks.flow_preset"),
                                           ("mapping.carve=nan", "mapping.carve"),
                                           ("mapping.w_sc=-0.5", "mapping.w_sc"),
                                           ("mapping.sc_every=0", "mapping.sc_every"),
                                           ("refine.remask_rounds=11", "refine.remask_rounds"),
                                           ("refine.remask_veto_from=-1", "refine.remask_veto_from"),
                                           ("refine.final_w_depth=nan", "refine.final_w_depth"),
                                           ("refine.views=some", "refine.views"),
                                           ("masks.rigid_factor=0", "masks.rigid_factor"),
                                           ("masks.rigid_factor=1000", "masks.rigid_factor"),
                                           ("features.provider=sam9", "features.provider"),
                                           ("ba.span=0", "ba.span")])
def test_absurd_values_are_named(override, key):
    with pytest.raises(InputError, match=key):
        validate_config(load_config(None, [override]))


@pytest.mark.parametrize("override, key", [("masks_rounds.map_photo=2", "masks_rounds.map_photo"),
                                           ("refine.remask_trust_map=true", "remask_trust_map"),
                                           ("refine.remask_rigid_factor=2", "remask_rigid_factor")])
def test_removed_and_mistyped_keys_fail_to_load(override, key):
    with pytest.raises(InputError, match=key):
        load_config(None, [override])


@pytest.mark.parametrize("path", ABLATIONS, ids=[p.stem for p in ABLATIONS])
def test_ablation_configs_load(path):
    validate_config(load_config(path))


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
