"""Semantic image features (issue 5, section 1): per-frame feature providers and the
auto-encoder that compresses their D dims to the d_sem dims the Gaussians render.

    provider = make_provider("auto", SEQ_DIR)            # files, else dino, else plain
    ae, err = fit_sequence_autoencoder(provider, iter_frames(seq), n_frames=8)
    target = encode_map(ae, provider(rgb, i, stem), (W, H))   # (H, W, d_sem)

Providers: :mod:`rosejax.features.providers` (files, plain), :mod:`rosejax.features.dino`.
"""

from rosejax.features.autoencoder import (
    AE_D_SEM,
    AutoEncoder,
    decode,
    encode,
    encode_map,
    fit_sequence_autoencoder,
    init_autoencoder,
    iter_frames,
    reconstruction_error,
    sample_features,
    train_autoencoder,
)
from rosejax.features.dino import DinoProvider, dino_available, find_dino_weights
from rosejax.features.providers import (
    FEATURES_DIR,
    PLAIN_DIM,
    PROVIDER_NAMES,
    FeatureProvider,
    FilesProvider,
    PlainProvider,
    make_provider,
)

__all__ = [
    "AE_D_SEM",
    "FEATURES_DIR",
    "PLAIN_DIM",
    "PROVIDER_NAMES",
    "AutoEncoder",
    "DinoProvider",
    "FeatureProvider",
    "FilesProvider",
    "PlainProvider",
    "decode",
    "dino_available",
    "encode",
    "encode_map",
    "find_dino_weights",
    "fit_sequence_autoencoder",
    "init_autoencoder",
    "iter_frames",
    "make_provider",
    "reconstruction_error",
    "sample_features",
    "train_autoencoder",
]
