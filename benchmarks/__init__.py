"""Benchmarks for ``make bench``: each suite returns dotted figure names -> numbers.

Speed claims are ratios measured side by side in one run (these machines are shared and noisy).
"""
