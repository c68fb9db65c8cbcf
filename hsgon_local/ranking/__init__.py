"""Choosing where to go: the semantic score, baselines, the fallback, the frontier baseline, prompts.

May import: hsgon_local.types, hsgon_local.graph, hsgon_local.mapping.
"""
