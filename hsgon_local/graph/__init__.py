"""The hierarchical scene graph (room -> workspace -> object): nodes, association, merge, spatial index.

May import: hsgon_local.types.
"""
