"""The episode runner, its metrics, the episode sets, configured episodes, and the oracle reference (the upper
bound, filled from the truth by the runner alone).

May import: types, mapping, graph, perception, ranking, agent, config, world, envs.
"""
