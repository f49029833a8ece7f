"""Normalisation frames: name → half extent of the target cube (``x_norm = (x_raw − center) · scale``)."""
FRAMES = {"unit_cube": 0.5, "sym_unit_cube": 1.0}  # [-0.5, 0.5]^3 (GEM3D), [-1, 1]^3 (3DShape2VecSet)
