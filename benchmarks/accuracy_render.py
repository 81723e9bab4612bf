"""Accuracy of the tiled renderer against the dense reference (not a test): prints the max
absolute error of every output and the max relative error of every gradient over random scenes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rosejax import Camera, Gaussians
from rosejax.raster import render
from rosejax.raster.reference import render_reference


def scene(n, seed, d):
    r = np.random.default_rng(seed)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Gaussians(f(np.c_[r.uniform(-1, 1, n), r.uniform(-0.8, 0.8, n), r.uniform(1.5, 4, n)]),
                     f(np.log(r.uniform(0.01, 0.3, (n, 3)))), f(r.normal(size=(n, 4))), f(r.normal(size=n) + 1),
                     f(r.uniform(size=(n, 3))), f(r.normal(size=(n, d))))


def main():
    cam = Camera(60.0, 62.0, 40.2, 29.7, 81, 61)
    w2c = jnp.asarray([[0.998, 0, 0.0628, 0.02], [0, 1, 0, -0.01], [-0.0628, 0, 0.998, 0.05], [0, 0, 0, 1]], jnp.float32)
    worst_val, worst_grad = {}, {}
    for seed in range(4):
        g = scene(400, seed, d=8)
        out = render(g, w2c, cam, jnp.array([0.1, 0.2, 0.3]))
        ref = render_reference(g, w2c, cam, jnp.array([0.1, 0.2, 0.3]))
        for k, a, b in zip(("color", "depth", "features", "alpha"), (out.color, out.depth, out.features, out.alpha), ref):
            worst_val[k] = max(worst_val.get(k, 0.0), float(jnp.max(jnp.abs(a - b))))
        wts = [np.random.default_rng(seed + k).normal(size=x.shape) for k, x in enumerate(ref)]

        def loss_fast(g, w, c):
            o = render(g, w, c, jnp.array([0.1, 0.2, 0.3]), capacity=1 << 15, check=False)
            return sum(jnp.sum(x * wt) for x, wt in zip((o.color, o.depth, o.features, o.alpha), wts))

        def loss_ref(g, w, c):
            return sum(jnp.sum(x * wt) for x, wt in zip(render_reference(g, w, c, jnp.array([0.1, 0.2, 0.3])), wts))

        ga = jax.grad(loss_fast, argnums=(0, 1, 2))(g, w2c, cam)
        gb = jax.grad(loss_ref, argnums=(0, 1, 2))(g, w2c, cam)
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ga), jax.tree_util.tree_leaves(gb)):
            k = jax.tree_util.keystr(path)
            rel = float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(b)) + 1e-12))
            worst_grad[k] = max(worst_grad.get(k, 0.0), rel)
    print("max |render - reference| over 4 scenes (400 Gaussians, 81x61, d=8):")
    for k, v in worst_val.items():
        print(f"  {k:9s} {v:.2e}")
    print("max |grad - reference grad| / max |reference grad|:")
    for k, v in worst_grad.items():
        print(f"  {k:28s} {v:.2e}")


if __name__ == "__main__":
    main()
