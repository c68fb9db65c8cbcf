"""The episode runner, its metrics, the episode sets and the oracle reference.

May import: everything below it (types ... envs, config), never bench, robot or cli.
"""
