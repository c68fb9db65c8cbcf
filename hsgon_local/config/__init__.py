"""The run configuration: ``RunConfig`` and its TOML, the registry of adapter configs (each family's config
lives beside its code and registers itself; the registry imports it on first lookup), profiles as data.

May import: types.
"""
