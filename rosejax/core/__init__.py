"""The pure-JAX SLAM core: types, state, the step, tracking, mapping, losses, keyframes, Lie algebra."""
