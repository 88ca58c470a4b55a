"""Synthetic Atlanta-world scene generator (`atlasgs-make-scene`).

Python API: `from atlasgs_ns.synth.make_scene import make_scene`.
"""
