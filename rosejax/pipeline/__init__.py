"""The driver of ``python -m rosejax.run``: stages over explicit state, and the outputs."""
