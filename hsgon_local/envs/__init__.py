"""Environments the runner speaks to: the offline box world and live AI2-THOR (and its scene export).

May import: types, mapping, world.
"""
