"""The model registry: which file serves which role, where it comes from, its checksum (``registry``,
``locations``, ``files``); developer tools for model files in ``tools``.

May import: types.
"""
