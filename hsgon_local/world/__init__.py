"""The offline world: scenes, houses, scene preparation, the box renderer, the evaluator's truth and the
receptacle graphs built from it.

May import: types, mapping, graph.
"""
