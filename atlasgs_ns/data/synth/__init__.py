"""Synthetic Atlanta-world scene generator (`atlasgs-make-scene`).

Python API: `from atlasgs_ns.data.synth.make_scene import make_scene`.
"""
