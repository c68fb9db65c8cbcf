"""From frames to graph material: the detect -> name -> segment pipeline and the LVLM answer cache.

May import: hsgon_local.types, hsgon_local.graph.
"""
