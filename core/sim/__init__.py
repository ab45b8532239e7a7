"""The simulated scene: phantom, needle, thread and grippers, its stereo renderer and physics.

It exists to exercise the real pipeline end to end. Perception code never imports the
ground-truth parts of this package.
"""
