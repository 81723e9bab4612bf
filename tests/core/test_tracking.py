"""Pose-only tracking against a map fitted to a synthetic room with known poses."""

import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.data.synthetic import generate
from rosejax.backend.reseed import seed_from_depth
from tests.helpers import fit_map
from rosejax.errors import InputError
from rosejax.core.tracking import TrackingConfig, track


def _pose_error(w2c_a, w2c_b):
    a, b = np.linalg.inv(w2c_a), np.linalg.inv(w2c_b)
    r = a[:3, :3].T @ b[:3, :3]
    return np.linalg.norm(a[:3, 3] - b[:3, 3]), np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


@pytest.mark.compiled
def test_tracking_recovers_the_pose_of_a_new_frame():
    s = generate("static", frames=9, size=(120, 90))
    cam = s.camera()
    keys = [0, 4, 8]
    g = seed_from_depth(s.rgb[keys], s.depth[keys], s.masks[keys], s.c2w[keys], s.K, 2)
    views = [(jnp.asarray(s.w2c[k], jnp.float32), jnp.asarray(s.rgb[k] / 255.0, jnp.float32),
              jnp.asarray(s.depth[k]), jnp.ones((90, 120))) for k in keys]
    g = fit_map(g, views, cam, 60)
    i, start = 6, 4  # track frame 6 from the pose of frame 4 (a constant-position guess)
    t0, r0 = _pose_error(s.w2c[start], s.w2c[i])
    assert t0 > 0.02 and r0 > 1.0  # the guess is ~3 cm and ~1.7 degrees off
    res = track(g, cam, s.rgb[i] / 255.0, s.w2c[start], cfg=TrackingConfig(levels=(1,), iters=(100,)))
    t1, r1 = _pose_error(np.asarray(res.w2c, np.float64), s.w2c[i])
    assert t1 < 0.006 and r1 < 0.2, (t1, r1)


def test_tracking_config_rejects_absurd_values():
    with pytest.raises(InputError, match="levels"):
        TrackingConfig(levels=(2, 1), iters=(10,))
    with pytest.raises(InputError, match="tau_sil"):
        TrackingConfig(tau_sil=1.5)
