"""Choosing where to go: the semantic score, baselines, the fallback, the frontier baseline, prompts, and the
configs of the rankers without a model (``config``, registered like every adapter's).

May import: types, graph, mapping, config.

Never world or evaluation (nor through any chain of imports): a ranker ranks the agent's graph, never the truth.
"""
