"""The run configuration: typed configs, the registry of adapter configs, profiles, TOML.

May import: hsgon_local.types, hsgon_local.models (and the layers its builders assemble).
"""
