import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from rosejax.core.lie import rotation_angle_deg, se3_exp, so3_exp


def test_so3_exp_matches_scipy_and_is_smooth_at_zero():
    for w in ([0.3, -0.2, 0.9], [1e-6, 0, 0], [0.0, 0.0, 0.0]):
        np.testing.assert_allclose(np.asarray(so3_exp(jnp.array(w))), Rotation.from_rotvec(w).as_matrix(), atol=1e-6)
    g = jax.jacfwd(lambda w: so3_exp(w).reshape(-1))(jnp.zeros(3))
    assert bool(jnp.all(jnp.isfinite(g)))
    assert abs(float(rotation_angle_deg(so3_exp(jnp.array([0.0, 0.5, 0.0])))) - np.degrees(0.5)) < 1e-3


def test_se3_exp_translation_and_inverse():
    xi = jnp.array([0.1, -0.3, 0.2, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(se3_exp(xi)[:3, 3]), [0.1, -0.3, 0.2], atol=1e-7)
    xi = jnp.array([0.1, -0.3, 0.2, 0.4, -0.1, 0.25])
    np.testing.assert_allclose(np.asarray(se3_exp(xi) @ se3_exp(-xi)), np.eye(4), atol=1e-6)
