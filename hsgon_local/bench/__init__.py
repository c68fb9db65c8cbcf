"""Benchmarks: runs over episode sets, results files, provenance, statistics, reports, latency, cost.

May import: everything but cli.
"""
