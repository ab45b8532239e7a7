"""stitch core: pure, deterministic computation (numpy in, frozen dataclasses out).

Conventions used everywhere in this package:

* Units are metres and radians. People see millimetres and degrees only at the edges.
* ``T_a_b`` is a 4x4 homogeneous transform that maps points expressed in frame ``b`` into
  frame ``a`` (equivalently: the pose of frame ``b`` in frame ``a``):
  ``p_a = T_a_b @ p_b``. So ``T_world_left`` is the left camera's pose in the world.
* Point sets are ``(N, 3)`` float arrays; single vectors are ``(3,)``.
* Camera frames follow OpenCV: x right, y down, z forward along the optical axis.
* The world frame of the simulator: origin at the wound centre on the pad's top surface,
  x across the wound (image right), y along the wound (away from the camera), z up.
* Nothing in ``core`` reads files, sockets or clocks, or draws unseeded random numbers:
  time and randomness come in as arguments (a seeded ``numpy.random.Generator``).
"""
