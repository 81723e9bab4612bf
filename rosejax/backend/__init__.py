"""The back end: bundle adjustment, frame filling, refinement, reseeding, carving, mask rounds, mesh."""
