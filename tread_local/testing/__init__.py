"""Helpers for writing test data (as numpy.testing and torch.testing are): coded frames, the non-v3.0 sources'
writers, a headless Chromium driver. Shared by the tests and the benchmarks (scripts/); nothing else in tread_local
imports this package (tests/test_layers.py), and it never imports pytest."""
