"""Speed and memory benchmarks; run ``python -m benchmarks --help``."""
