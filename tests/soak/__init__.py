"""Soak: SIGKILL fault runs and a bounded load test against a real `veriros serve` (run with `make soak`)."""
