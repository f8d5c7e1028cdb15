"""Small helpers shared by every layer: strict YAML config loading and atomic file writes.

This package imports only the standard library, numpy and PyYAML, so any layer may use it.
"""
