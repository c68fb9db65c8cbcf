"""The HSG-ON agent (observations in, actions out) and its assembly from a run configuration (``assembly``:
``make_backend``, ``make_agent``), the one a robot integrator, ``hsgon episode`` and a benchmark worker build.

May import: types, mapping, graph, perception, ranking, config.

Never world or evaluation (nor through any chain of imports): the agent never sees the truth.
"""
