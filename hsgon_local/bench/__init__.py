"""Benchmarks: runs over episode sets, results files, provenance, statistics, reports, latency, cost.

May import: types, mapping, graph, perception, ranking, agent, config, models, models.tools, adapters, world, envs,
evaluation.
"""
