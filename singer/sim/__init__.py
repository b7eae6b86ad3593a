"""The simulator: Gaussian-splat scenes, the CPU splat renderer, quadrotor dynamics, collisions."""
