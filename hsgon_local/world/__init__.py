"""The offline world: scenes, houses, scene preparation, the box renderer and the evaluator's truth.

May import: hsgon_local.types, hsgon_local.mapping.
"""
