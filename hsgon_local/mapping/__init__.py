"""Where the agent can go: the reachable grid and its planner, the agent's free-space map, rooms and doorways.

May import: types.
"""
