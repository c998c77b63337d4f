"""Benchmarks behind `diffphy bench`."""
