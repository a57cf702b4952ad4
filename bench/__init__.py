"""The benchmark suite (`make bench` runs every bench_*.py; results go to bench/RESULTS.md)."""
