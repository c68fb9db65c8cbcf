"""The model registry: which file serves which role, where it comes from, its checksum; tools for model files.

May import: hsgon_local.types.
"""
