"""The semantic auto-encoder: D-dim image features <-> d_sem-dim features that the Gaussians carry.

As in LangSplat (and RoSe-SLAM after it), the map does not render the provider's D-dim
features (384 for DINOv2): an MLP encoder compresses them to d_sem (16) dims, the Gaussians
carry and render those, and a decoder maps rendered features back to D. The auto-encoder is
trained once, on feature vectors sampled from the first frames of the sequence, then frozen.

    ae, err = fit_sequence_autoencoder(provider, iter_frames(seq), n_frames=8)
    target = encode_map(ae, provider(rgb, i, stem), (W, H))      # (H, W, d_sem) per frame

Inputs are standardised per dimension with the training samples' mean and std, kept inside
the module, so ``encode`` / ``decode`` take and return raw provider features. Loss: L1 of the
reconstruction in standardised units (every dimension counts alike, whatever its unit) plus
the cosine distance of the raw decoded vector to the raw input (LangSplat's cosine term: the
direction of a feature vector is what similarity search uses). Training is a jitted lax.scan
of Adam steps on random mini-batches: deterministic for a given seed on a given machine.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int

from rosejax.errors import InputError

#: rendered feature dimension (the paper's low-dimensional semantic feature)
AE_D_SEM: int = 16
#: hidden width of the encoder (D -> 64 -> d_sem) and of the decoder (d_sem -> 64 -> D)
AE_HIDDEN: int = 64
#: Adam steps, mini-batch size, peak learning rate (cosine-decayed to AE_LR_FINAL x of it):
#: ~2-3 s for D = 384 on 2 CPU cores (13 epochs of 20k samples); 1024-sample batches or 1500
#: steps cost 2-4x more for no gain on held-out data
AE_STEPS: int = 1000
AE_BATCH: int = 256
AE_LR: float = 1e-2
AE_LR_FINAL: float = 0.02
#: weight of the cosine term against the L1 term
AE_COSINE_WEIGHT: float = 1.0
#: per-dimension std floor, as a fraction of the mean std: a dimension that barely varies (a and
#: b of a grey scene) is not amplified into noise that dominates the L1 term
AE_STD_FLOOR: float = 0.1
#: frames sampled and feature vectors per frame for fit_sequence_autoencoder (20k samples)
AE_FRAMES: int = 8
AE_SAMPLES_PER_FRAME: int = 2500
#: fraction of the samples held out to measure the reconstruction error
AE_HOLDOUT: float = 0.1
_EPS: float = 1e-8


class MLP(eqx.Module):
    """x -> W_n gelu(... gelu(W_1 x + b_1) ...) + b_n on the last axis of any (..., in) array.

    Only array leaves (no activation function in the pytree), so a plain ``jax.jit`` accepts
    an :class:`AutoEncoder` as an argument, as ``eqx.filter_jit`` does."""

    weights: tuple[Float[Array, "o i"], ...]
    biases: tuple[Float[Array, " o"], ...]

    @property
    def in_size(self) -> int:
        return self.weights[0].shape[1]

    @property
    def out_size(self) -> int:
        return self.weights[-1].shape[0]

    def __call__(self, x: Float[Array, "... i"]) -> Float[Array, "... o"]:
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w.T + b
            if k < len(self.weights) - 1:
                x = jax.nn.gelu(x)
        return x


def _mlp(sizes: list[int], rng: np.random.Generator) -> MLP:
    # PyTorch / equinox default init, U(+-1/sqrt(fan_in)); numpy so that building a module is
    # instant in every mode (jax.random under disable_jit compiles each primitive: ~10 s)
    ws, bs = [], []
    for i, o in itertools.pairwise(sizes):
        lim = 1.0 / np.sqrt(i)
        ws.append(jnp.asarray(rng.uniform(-lim, lim, (o, i)), jnp.float32))
        bs.append(jnp.asarray(rng.uniform(-lim, lim, o), jnp.float32))
    return MLP(tuple(ws), tuple(bs))


class AutoEncoder(eqx.Module):
    """Frozen feature auto-encoder, a pytree of arrays. ``dim`` = D, ``d_sem`` = latent size;
    ``mean`` / ``scale`` standardise the raw features before the encoder."""

    encoder: MLP
    decoder: MLP
    mean: Float[Array, " D"]
    scale: Float[Array, " D"]

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    @property
    def d_sem(self) -> int:
        return self.encoder.out_size


def init_autoencoder(dim: int, d_sem: int = AE_D_SEM, seed: int = 0, hidden: int = AE_HIDDEN,
                     mean=None, scale=None) -> AutoEncoder:
    """A freshly initialised D -> hidden -> d_sem -> hidden -> D auto-encoder (identity
    standardisation unless given)."""
    if not (int(dim) >= 1 and int(d_sem) >= 1 and int(hidden) >= 1):
        raise InputError(f"auto-encoder: expected D, d_sem, hidden >= 1, got {dim}, {d_sem}, "
                         f"{hidden}")
    rng = np.random.default_rng(int(seed))
    enc = _mlp([int(dim), int(hidden), int(d_sem)], rng)
    dec = _mlp([int(d_sem), int(hidden), int(dim)], rng)
    mean = jnp.zeros(dim, jnp.float32) if mean is None else jnp.asarray(mean, jnp.float32)
    scale = jnp.ones(dim, jnp.float32) if scale is None else jnp.asarray(scale, jnp.float32)
    return AutoEncoder(enc, dec, mean, scale)


def encode(ae: AutoEncoder, feats: Float[Array, "... D"]) -> Float[Array, "... d_sem"]:
    """Raw provider features -> latent features. Pure, jittable, differentiable."""
    return ae.encoder((jnp.asarray(feats, jnp.float32) - ae.mean) / ae.scale)


def decode(ae: AutoEncoder, z: Float[Array, "... d_sem"]) -> Float[Array, "... D"]:
    """Latent (e.g. rendered) features -> raw provider features. Pure, jittable, differentiable."""
    return ae.decoder(jnp.asarray(z, jnp.float32)) * ae.scale + ae.mean


def reconstruction_loss(ae: AutoEncoder, x: Float[Array, "P D"]) -> Float[Array, ""]:
    """L1 in standardised units + AE_COSINE_WEIGHT x (1 - cos(decoded, x)) on raw vectors."""
    xs = (x - ae.mean) / ae.scale
    ys = ae.decoder(ae.encoder(xs))
    y = ys * ae.scale + ae.mean
    cos = jnp.sum(x * y, -1) / (jnp.linalg.norm(x, axis=-1) * jnp.linalg.norm(y, axis=-1) + _EPS)
    return jnp.mean(jnp.abs(ys - xs)) + AE_COSINE_WEIGHT * jnp.mean(1.0 - cos)


@eqx.filter_jit
def _relative_error(ae: AutoEncoder, x: Float[Array, "P D"]) -> Float[Array, ""]:
    r = decode(ae, encode(ae, x)) - x
    return jnp.sqrt(jnp.sum(r * r) / (jnp.sum((x - x.mean(0)) ** 2) + _EPS))


def reconstruction_error(ae: AutoEncoder, x: Float[Array, "P D"]) -> float:
    """Relative RMS error ||decode(encode(x)) - x|| / ||x - mean(x)|| over the set (0 = exact,
    1 = no better than predicting the mean)."""
    return float(_relative_error(ae, jnp.asarray(x, jnp.float32)))


def _standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(0)
    std = x.std(0)
    floor = AE_STD_FLOOR * float(std.mean()) if float(std.mean()) > 0 else 1.0
    return mean.astype(np.float32), np.maximum(std, floor).astype(np.float32)


@eqx.filter_jit
def _train(ae: AutoEncoder, x: Float[Array, "P D"], batches: Int[Array, "steps B"],
           lr: float) -> tuple[AutoEncoder, Float[Array, " steps"]]:
    # only the two MLPs train; the standardisation stays the one measured on the data
    steps = batches.shape[0]
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=AE_LR_FINAL))

    def rebuild(p) -> AutoEncoder:
        return AutoEncoder(p[0], p[1], ae.mean, ae.scale)

    def step(carry, idx):
        p, s = carry
        loss, g = jax.value_and_grad(lambda q: reconstruction_loss(rebuild(q), x[idx]))(p)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), loss

    params = (ae.encoder, ae.decoder)
    (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), batches)
    return rebuild(params), losses


def train_autoencoder(samples: Float[np.ndarray, "P D"], d_sem: int = AE_D_SEM,
                      steps: int = AE_STEPS, seed: int = 0, batch_size: int = AE_BATCH,
                      learning_rate: float = AE_LR, hidden: int = AE_HIDDEN) -> AutoEncoder:
    """Train an auto-encoder D -> d_sem -> D on raw feature vectors (P, D); deterministic for a
    seed. The per-dimension mean/std of ``samples`` become the module's standardisation."""
    x = np.asarray(samples, np.float32)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] < 1:
        raise InputError(f"auto-encoder samples: expected a (P, D) array with P >= 2, got shape "
                         f"{x.shape}")
    if not np.isfinite(x).all():
        raise InputError("auto-encoder samples: expected finite values, got NaN/inf")
    if not int(steps) >= 1:
        raise InputError(f"auto-encoder steps: expected >= 1, got {steps!r}")
    mean, scale = _standardisation(x)
    rng = np.random.default_rng(int(seed))
    ae = init_autoencoder(x.shape[1], d_sem, rng.integers(2**31), hidden, mean, scale)
    # mini-batches drawn up front with numpy (with replacement): the same on every backend,
    # and no PRNG inside the scan (threefry doubles the compile time)
    batches = rng.integers(0, x.shape[0], (int(steps), int(min(batch_size, x.shape[0]))))
    ae, _ = _train(ae, jnp.asarray(x), jnp.asarray(batches, jnp.int32), float(learning_rate))
    return ae


# --- sequences --------------------------------------------------------------------------------


def iter_frames(seq, indices: Iterable[int] | None = None):
    """(rgb, index, stem) of a :class:`rosejax.io.Sequence`'s frames (RGB only, no depth)."""
    for i in range(len(seq)) if indices is None else indices:
        yield seq.load_rgb(i), int(i), seq.stems[i]


def _unpack(frame) -> tuple[np.ndarray, int, str]:
    if hasattr(frame, "rgb"):
        return frame.rgb, int(frame.index), str(frame.stem)
    rgb, index, stem = frame
    return rgb, int(index), str(stem)


def sample_features(provider, frames: Iterable, n_frames: int = AE_FRAMES,
                    samples_per_frame: int = AE_SAMPLES_PER_FRAME,
                    seed: int = 0) -> Float[np.ndarray, "P D"]:
    """Feature vectors of up to ``samples_per_frame`` random grid cells (without replacement;
    all cells of a smaller grid) from each of the first ``n_frames`` frames. ``frames`` yields
    (rgb, index, stem) tuples or Frame-like objects (.rgb, .index, .stem)."""
    rng = np.random.default_rng(seed)
    out = []
    for k, frame in enumerate(frames):
        if k >= n_frames:
            break
        rgb, index, stem = _unpack(frame)
        f = np.asarray(provider(rgb, index, stem), np.float32)
        cells = f.reshape(-1, f.shape[-1])
        take = min(int(samples_per_frame), cells.shape[0])
        out.append(cells[rng.choice(cells.shape[0], take, replace=False)])
    if not out:
        raise InputError("auto-encoder: the sequence has no frames to sample features from")
    return np.concatenate(out)


def fit_sequence_autoencoder(provider, frames: Iterable, n_frames: int = AE_FRAMES,
                             samples_per_frame: int = AE_SAMPLES_PER_FRAME,
                             d_sem: int = AE_D_SEM, seed: int = 0, steps: int = AE_STEPS,
                             ) -> tuple[AutoEncoder, float]:
    """Sample features of the first ``n_frames`` frames, train on 90 % of them, and return the
    frozen auto-encoder and its relative reconstruction error on the held-out 10 %
    (:func:`reconstruction_error`)."""
    x = sample_features(provider, frames, n_frames, samples_per_frame, seed)
    perm = np.random.default_rng(seed + 1).permutation(x.shape[0])
    n_val = round(AE_HOLDOUT * x.shape[0]) if x.shape[0] >= 20 else 0
    val, train = x[perm[:n_val]], x[perm[n_val:]]
    ae = train_autoencoder(train, d_sem=d_sem, steps=steps, seed=seed)
    err = reconstruction_error(ae, val if n_val else train)
    return ae, err


def resize_matrix(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) linear-interpolation weights between two grids spanning the same extent
    (half-pixel aligned, edges clamped), with a triangle kernel widened by n_in / n_out when
    shrinking: jax.image.resize(..., "linear", antialias=True) along one axis, as a matrix."""
    s = min(1.0, n_out / n_in)
    src = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    w = np.maximum(0.0, 1.0 - np.abs(src[:, None] - np.arange(n_in)[None, :]) * s)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def _resize_axis(z: Float[Array, "h w d"], n_out: int, axis: int) -> Float[Array, "H W d"]:
    """Linear resize of one axis, as resize_matrix. Enlarging: each output mixes 2 inputs, so
    two gathers (~10x cheaper than the dense matrix on a 120 -> 240 axis); shrinking: the
    (antialiased) matrix."""
    n_in = z.shape[axis]
    if n_out == n_in:
        return z
    if n_out < n_in:
        return jnp.moveaxis(jnp.tensordot(resize_matrix(n_out, n_in), z, axes=(1, axis)), 0, axis)
    src = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
    lo = np.floor(src).astype(np.int32)
    hi = np.minimum(lo + 1, n_in - 1)
    shape = [1] * z.ndim
    shape[axis] = n_out
    t = jnp.asarray((src - lo).astype(np.float32).reshape(shape))
    return jnp.take(z, lo, axis=axis) * (1 - t) + jnp.take(z, hi, axis=axis) * t


@eqx.filter_jit
def encode_map(ae: AutoEncoder, feats: Float[Array, "h w D"],
               out_size: tuple[int, int]) -> Float[Array, "H W d_sem"]:
    """The per-frame semantic target: a provider's (h', w', D) grid encoded to d_sem, then
    resized bilinearly (half-pixel aligned: both grids span the whole image; antialiased when
    shrinking, as jax.image.resize "linear") to out_size = (W, H). Encoding before resizing costs
    (H W) / (h' w') x less (230x for a 16 x 21 DINO grid at 320x240) and gives the same map up
    to the interpolation of the encoder's non-linearity. Jitted (out_size static); one compile
    per grid shape."""
    w, h = (int(v) for v in out_size)
    z = encode(ae, feats)
    return _resize_axis(_resize_axis(z, h, 0), w, 1)
