"""Learning: Parquet streams, behavioral cloning, DAgger helpers and offline IQL."""
