"""The core's parameter dataclasses built from a config dict (through :class:`Settings`).

A core field takes the config key of the same name in its section (``tracking`` ->
``TrackingConfig``, ``mapping`` -> ``StepParams``, ``refine`` -> ``RefineParams``); the few that
differ are spelled out here. Fields without a config key keep the dataclass's default.
"""

from __future__ import annotations

import dataclasses

from rosejax.backend.refine import RefineParams
from rosejax.config.schema import Settings
from rosejax.core.step import StepParams
from rosejax.core.tracking import TrackingConfig
from rosejax.errors import InputError
from rosejax.frontend.masks import MaskConfig

#: the mask presets: the online masks (``masks``) and the offline rounds' (``masks`` with the
#: keys of ``masks_rounds`` replaced)
MASK_PRESETS: tuple[str, ...] = ("online", "rounds")


def settings(cfg: dict | Settings) -> Settings:
    return cfg if isinstance(cfg, Settings) else Settings.from_dict(cfg)


def _shared(section, cls) -> dict:
    """The values of ``section`` whose names are fields of ``cls``."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section) if f.name in names}


def step_params(cfg: dict, semantic: bool = True) -> tuple[StepParams, RefineParams]:
    """Static step settings from the config. ``semantic``: a feature provider runs (without one
    the feature terms are exactly 0, so L_sem and L_sc are switched off rather than computed)."""
    s = settings(cfg)
    t, m, r = s.tracking, s.mapping, s.refine
    tracking = TrackingConfig(**{**_shared(t, TrackingConfig), "w_sem": t.w_sem if semantic else 0.0})
    sp = StepParams(**{**_shared(m, StepParams), "tracking": tracking, "w_sem": m.w_sem if semantic else 0.0,
                       "w_sc": m.w_sc if semantic and m.semantic_consistency else 0.0})
    rp = RefineParams(**{**_shared(r, RefineParams), "step": sp, "refine_poses": r.poses, "refine_focal": r.focal})
    return sp, rp


def mask_config(cfg: dict, preset: str = "online") -> MaskConfig:
    """The masks of a preset: ``online`` (the ``masks`` section) or ``rounds`` (the offline mask
    rounds: ``masks`` with the keys of ``masks_rounds`` replaced). Unknown keys -> InputError."""
    if preset not in MASK_PRESETS:
        raise InputError(f"mask preset {preset!r}: expected one of {', '.join(MASK_PRESETS)}")
    s = settings(cfg)
    if preset == "online":
        return s.masks
    return dataclasses.replace(s.masks, **dataclasses.asdict(s.masks_rounds))
