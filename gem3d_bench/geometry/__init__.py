"""Geometry kernels with no pipeline knowledge (loading, sampling, topology, watertighting, medial axes, rays)."""
