"""The expert: RRT* branches (OMPL), their time parameterization, and the MPC that flies them."""
