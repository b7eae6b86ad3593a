"""Benchmarks: `python -m bench [TOPIC ...]` runs bench/bench_<topic>.py main() functions."""
