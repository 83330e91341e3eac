"""The bottom package: configuration schemas and loaders, paths, units, integer helpers.

Every other package may import ``core``; ``core`` imports none of them.
"""
