"""The hierarchical scene graph (room -> workspace -> object): points, nodes, the local graph of a frame,
association, merge, spatial index.

May import: types.
"""
