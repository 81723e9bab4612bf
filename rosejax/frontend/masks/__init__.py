"""Spatial-temporal motion masks (paper Eq. 4-7) and the long-term movable-object case.

For frame t the mask is ``M_t = M_global ∪ M_local ∪ M_seg`` (Eq. 7), plus mover tracks. The
package, by concern:

* :mod:`.config`: :class:`MaskConfig` (the ``masks`` config section), its validation, and the
  sizes a masker derives from its camera (:class:`~.config.MaskGeometry`);
* :mod:`.references`: the references, the long-term keyframe I* (Eq. 4) and the local window;
* :mod:`.evidence`: per reference, the Sampson test (Eq. 6) and the rigid-flow + colour test
  against the static map's depth, then the frame's vote (JAX kernels and slow references);
* :mod:`.objects`: ``M_seg``, whole objects (graph cut or superpixels), and the snapshot of a
  mover come to rest;
* :mod:`.tracks`: mover tracks carried along the flow, confirmed movers that stay masked;
* :mod:`.backfill`: a mover just confirmed is carried back through the earlier frames (the
  long-term case), and the Gaussians seeded on it are found (:func:`anchored_in_mask`);
* :mod:`.maskops`: connected components and carrying masks along a flow;
* :mod:`.masker`: :class:`MotionMasker`, which runs those stages frame by frame over a
  :class:`~.masker.MaskerState`.
"""

from rosejax.frontend.masks.backfill import (BACKFILL_MAX_LAB_DISTANCE, BACKFILL_MOVER_FRAMES, BACKFILL_REGROW_FRAMES,
                                             anchored_in_mask)
from rosejax.frontend.masks.config import MaskConfig, validate_mask_config
from rosejax.frontend.masks.evidence import (depth_explained_residual, depth_explained_residual_reference,
                                             rigid_photometric_residual, rigid_photometric_residual_reference,
                                             rigid_residual, rigid_residual_reference, sampson_evidence)
from rosejax.frontend.masks.maskops import carried_lab_distance, carry, drop_small, new_regions
from rosejax.frontend.masks.masker import MaskerState, MaskResult, MotionMasker
from rosejax.frontend.masks.objects import (object_extent, object_snapshot, segment_vote, segment_vote_reference,
                                            snapshot_at_rest)
from rosejax.frontend.masks.references import long_term_scores

__all__ = [
    "BACKFILL_MAX_LAB_DISTANCE", "BACKFILL_MOVER_FRAMES", "BACKFILL_REGROW_FRAMES", "MaskConfig", "MaskResult",
    "MaskerState", "MotionMasker", "anchored_in_mask", "carried_lab_distance", "carry", "depth_explained_residual",
    "depth_explained_residual_reference", "drop_small", "long_term_scores", "new_regions", "object_extent",
    "object_snapshot", "rigid_photometric_residual", "rigid_photometric_residual_reference", "rigid_residual",
    "rigid_residual_reference", "sampson_evidence", "segment_vote", "segment_vote_reference", "snapshot_at_rest",
    "validate_mask_config",
]
