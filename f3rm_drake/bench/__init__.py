"""Benchmarks: ``python -m f3rm_drake.bench NAME [options]`` prints measured numbers."""
