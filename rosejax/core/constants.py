"""Named constants, in one place (as gsplat's Common.h keeps its rasterizer constants).

Every threshold the renderer, the losses and the SLAM loop compare against lives here, so that
the exact semantics stated in the issues have one home.
"""

# --- rasterizer (issue 2, section 3) -------------------------------------------------------
#: isotropic 2D dilation added to every projected covariance (pixels^2): Sigma2D += 0.3 I
DILATION_2D: float = 0.3
#: per-Gaussian alpha is clamped to this value
ALPHA_MAX: float = 0.99
#: a Gaussian whose alpha at a pixel is below this contributes nothing there
ALPHA_MIN: float = 1.0 / 255.0
#: a pixel stops before the Gaussian that would bring its transmittance below this
TRANSMITTANCE_MIN: float = 1e-4
#: Gaussians whose camera-space depth is <= this are culled
NEAR_PLANE: float = 0.01
#: side of a square screen tile, in pixels
TILE_SIZE: int = 8
#: number of depth-sorted Gaussians each tile composites per step of the tile loop
CHUNK_SIZE: int = 32
#: tiles composited together in one loop (sorted by list length; G x P x B floats stay in cache)
TILE_GROUP: int = 64
#: independent tile-group loops per render; XLA's CPU runtime runs independent loops on separate threads
PARALLEL_STREAMS: int = 2

# --- PLY / spherical harmonics --------------------------------------------------------------
#: degree-0 real spherical-harmonics constant, 1 / (2 sqrt(pi)); color = SH_C0 * f_dc + 0.5
SH_C0: float = 0.28209479177387814

# --- pixel quantities -----------------------------------------------------------------------
#: every pixel-sized setting (flow thresholds, blur radii, grid steps) is given for an image this
#: many pixels wide and scales with the working width: one reference for the whole package
REFERENCE_WIDTH: int = 320
