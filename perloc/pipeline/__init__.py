"""Pipelines: short sequences of the steps below (collect, features, learn, localize,
evaluate) that decide nothing themselves: the demo, the benchmark, the scale run."""
