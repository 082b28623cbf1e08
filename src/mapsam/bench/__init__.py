"""Benchmarks and their drawn fixtures, kept apart so that no product stage imports them."""
