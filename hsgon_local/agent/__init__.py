"""The HSG-ON agent: observations in, actions out.

May import: hsgon_local.types, mapping, graph, perception, ranking.
Never world or evaluation: the agent never sees the truth.
"""
