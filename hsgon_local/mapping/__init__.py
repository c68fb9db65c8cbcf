"""Where the agent can go: the reachable grid and its planner, rooms and doorways.

May import: hsgon_local.types.
"""
