"""rosejax: RoSe-SLAM (robust semantic-aware Gaussian-splatting SLAM) in JAX.

The public API (imported lazily, so that command-line tools that never touch JAX — readers,
evaluation, the synthetic generator — start without importing it):

- types: ``Gaussians``, ``Camera``
- the rasterizer: ``render(gaussians, world_to_camera, camera)``, ``render_with_capacity``,
  ``RenderOutput``
- the SLAM step (pure, jitted, lax.scan-shaped): ``slam_step``, ``init_state``, ``SlamState``,
  ``StepInputs``, ``StepParams``, ``StepOutputs``
- solvers: ``track`` (pose-only coarse-to-fine tracking), ``refine_global`` (the photometric map
  refinement), ``bundle_adjust_poses`` (keyframe bundle adjustment), ``estimate_focal``
  (self-calibration)
- the whole system: ``run_slam(sequence, config)``, ``open_sequence``, ``load_config``
"""

__version__ = "0.1.0"

#: public name -> the module that owns it
_EXPORTS = {
    "Gaussians": "rosejax.core.types",
    "Camera": "rosejax.core.types",
    "render": "rosejax.raster",
    "render_with_capacity": "rosejax.raster",
    "RenderOutput": "rosejax.raster",
    "slam_step": "rosejax.core.step",
    "StepInputs": "rosejax.core.step",
    "StepParams": "rosejax.core.step",
    "StepOutputs": "rosejax.core.step",
    "SlamState": "rosejax.core.state",
    "init_state": "rosejax.core.state",
    "track": "rosejax.core.tracking",
    "refine_global": "rosejax.backend.refine",
    "bundle_adjust_poses": "rosejax.backend.ba",
    "estimate_focal": "rosejax.init.focal",
    "run_slam": "rosejax.pipeline.driver",
    "open_sequence": "rosejax.io",
    "load_config": "rosejax.config",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # imported once
        return value
    raise AttributeError(f"module 'rosejax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
