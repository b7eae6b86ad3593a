"""A toy project for tests/pipeline/test_ray_cluster.py: functions sent through `ctx.map`."""
