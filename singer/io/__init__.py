"""File formats shared by stages: Foxglove-ready MCAP flight logs."""
