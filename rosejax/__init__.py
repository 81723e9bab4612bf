"""rosejax: RoSe-SLAM (robust semantic-aware Gaussian-splatting SLAM) in JAX."""

from rosejax.types import Camera, Gaussians

__all__ = ["Camera", "Gaussians"]
__version__ = "0.1.0"
