"""Network (backbone, neck, heads, detector), losses and decoding.

Import from the submodules, e.g. ``from monocd.models.detector import MonoCD, build_model``; this package
file stays import-free so that loading one part does not pull in the others.
"""
