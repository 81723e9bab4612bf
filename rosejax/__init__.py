"""rosejax: RoSe-SLAM (robust semantic-aware Gaussian-splatting SLAM) in JAX.

``rosejax.Gaussians`` and ``rosejax.Camera`` are imported lazily, so that command-line tools
that never touch JAX (readers, evaluation, the synthetic generator) start without importing it.
"""

__all__ = ["Camera", "Gaussians"]
__version__ = "0.1.0"


def __getattr__(name):
    if name in __all__:
        from rosejax import types

        return getattr(types, name)
    raise AttributeError(f"module 'rosejax' has no attribute {name!r}")
