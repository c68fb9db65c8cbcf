"""hsgon-local: HSG-ON object navigation, offline first. One subpackage per job, each with its import rule in its
docstring (docs/design.md, section 8; tests/test_layering.py checks them)."""
