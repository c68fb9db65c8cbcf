"""From frames to graph material: the detect -> name -> segment pipeline and the LVLM answer cache.

May import: types, graph.

Never world or evaluation (nor through any chain of imports): perception sees frames, never the truth.
"""
