"""Package data: the built-in scenes, and the script that builds the demo scenes.

May import: types.
"""
