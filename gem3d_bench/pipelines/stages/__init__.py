"""Stage modules; each registers itself with gem3d_bench.pipelines.stage.register_stage."""
