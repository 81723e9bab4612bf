"""Absurd values of a config -> InputError naming the key (types: :meth:`Settings.from_dict`)."""

from __future__ import annotations

import math

from rosejax.config.build import mask_config
from rosejax.config.schema import Settings
from rosejax.errors import InputError
from rosejax.features import PROVIDER_NAMES
from rosejax.frontend.masks import validate_mask_config


def _get(cfg: dict, dotted: str):
    node = cfg
    for k in dotted.split("."):
        node = node[k]
    return node


def validate_config(cfg: dict) -> None:
    """Absurd values -> InputError naming the key."""
    Settings.from_dict(cfg)  # unknown keys and wrong types first

    def need(ok, key, what):
        if not ok:
            raise InputError(f"config {key} = {_get(cfg, key)!r}: expected {what}")
    size = cfg["data"]["size"]
    need(size is None or (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and 16 <= v <= 8192
                                                                             for v in size)),
         "data.size", "[width, height] in pixels (16..8192) or null")
    need(cfg["prior"]["depth"] in ("flow", "sensor", "files"), "prior.depth", "flow, sensor or files")
    need(cfg["keyframes"]["flow_px"] > 0, "keyframes.flow_px", "a positive number of pixels")
    need(cfg["keyframes"]["max_gap"] >= 1, "keyframes.max_gap", "an integer >= 1")
    need(0 <= cfg["keyframes"]["blur_defer"] < 1, "keyframes.blur_defer", "a fraction in [0, 1) (0: off)")
    need(2 <= cfg["keyframes"]["ring_size"] <= 64, "keyframes.ring_size", "an integer in 2..64")
    need(cfg["mapping"]["iters"] >= 0 and cfg["mapping"]["init_iters"] >= 0, "mapping.iters", "iterations >= 0")
    need(1 <= cfg["mapping"]["seed_stride"] <= 64, "mapping.seed_stride", "an integer in 1..64")
    need(isinstance(cfg["mapping"]["carve"], (int, float)) and math.isfinite(cfg["mapping"]["carve"])
         and 0.0 <= cfg["mapping"]["carve"] < 1.0, "mapping.carve", "a fraction in [0, 1) (0: off)")
    need(cfg["refine"]["iters"] >= 0, "refine.iters", "iterations >= 0")
    need(isinstance(cfg["refine"]["remask_veto_from"], int) and 0 <= cfg["refine"]["remask_veto_from"] <= 10,
         "refine.remask_veto_from", "a round number in 0..10 (0: never)")
    need(isinstance(cfg["ba"]["span"], int) and 1 <= cfg["ba"]["span"] <= 16, "ba.span", "an integer in 1..16")
    need(isinstance(cfg["ba"]["coarse_span"], int) and 0 <= cfg["ba"]["coarse_span"] <= 16, "ba.coarse_span",
         "an integer in 0..16 (0: off)")
    need(isinstance(cfg["refine"]["remask_rounds"], int) and 0 <= cfg["refine"]["remask_rounds"] <= 10,
         "refine.remask_rounds", "an integer in 0..10")
    rigid = cfg["masks"]["rigid_factor"]
    need(isinstance(rigid, (int, float)) and math.isfinite(rigid) and 0.0 < rigid <= 100.0,
         "masks.rigid_factor", "a factor in (0, 100]")
    need(0.0 < cfg["refine"]["reseed_depth_diff"] <= 10.0, "refine.reseed_depth_diff", "a number in (0, 10]")
    need(isinstance(cfg["refine"]["reseed_carve"], (int, float)) and math.isfinite(cfg["refine"]["reseed_carve"])
         and 0.0 <= cfg["refine"]["reseed_carve"] < 1.0, "refine.reseed_carve", "a fraction in [0, 1)")
    need(math.isfinite(cfg["refine"]["final_w_depth"]) and 0.0 <= cfg["refine"]["final_w_depth"] <= 100.0,
         "refine.final_w_depth", "a weight in [0, 100]")
    for key in ("remask_iters", "final_iters"):
        need(isinstance(cfg["refine"][key], int) and cfg["refine"][key] >= 0, f"refine.{key}", "iterations >= 0")
    need(0 <= cfg["refine"]["opacity_reset"] < 1, "refine.opacity_reset", "an opacity in [0, 1) (0: off)")
    need(0 <= cfg["refine"]["prune_opacity"] < 1, "refine.prune_opacity", "an opacity in [0, 1)")
    need(cfg["refine"]["views"] in ("keyframes", "all"), "refine.views", "'keyframes' or 'all'")
    need(cfg["run"]["checkpoint_every"] >= 0, "run.checkpoint_every", "a number of keyframes >= 0 (0: none)")
    need(isinstance(cfg["refine"]["max_views"], int) and cfg["refine"]["max_views"] >= 1,
         "refine.max_views", "an integer >= 1")
    mib = cfg["refine"]["max_view_mib"]
    need(isinstance(mib, (int, float)) and math.isfinite(mib) and mib >= 0, "refine.max_view_mib",
         "MiB >= 0 (0: no limit)")
    need(cfg["init"]["calib_frames"] >= 2, "init.calib_frames", "an integer >= 2")
    need(cfg["init"]["calib_pairs"] >= 1, "init.calib_pairs", "an integer >= 1")
    for key in ("lr_rotation", "lr_translation", "lr_exposure"):
        v = cfg["tracking"][key]
        need(math.isfinite(v) and 0 <= v < 1, f"tracking.{key}", "a step size in [0, 1)")
    for key, v in cfg["mapping"].items():
        if key.startswith("lr_"):
            need(math.isfinite(v) and 0 <= v < 1, f"mapping.{key}", "a step size in [0, 1)")
    validate_mask_config(mask_config(cfg))
    fc = cfg["features"]
    need(fc["provider"] in PROVIDER_NAMES, "features.provider", ", ".join(PROVIDER_NAMES))
    need(isinstance(fc["d_sem"], int) and 1 <= fc["d_sem"] <= 64, "features.d_sem", "an integer in 1..64")
    need(isinstance(fc["ae_frames"], int) and fc["ae_frames"] >= 1, "features.ae_frames", "an integer >= 1")
    need(fc["ae_steps"] >= 1 and fc["ae_samples_per_frame"] >= 16, "features.ae_steps", "ae_steps >= 1 and "
         "ae_samples_per_frame >= 16")
    for key in ("w_sem", "w_sc", "w_occ", "occ_gain"):
        v = cfg["mapping"][key]
        need(math.isfinite(v) and v >= 0, f"mapping.{key}", "a weight >= 0")
    need(cfg["mapping"]["sc_factor"] in (1, 2, 4), "mapping.sc_factor", "1, 2 or 4")
    need(cfg["mapping"]["sc_every"] >= 1, "mapping.sc_every", "an integer >= 1")
