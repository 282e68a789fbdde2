"""Perceptive locomotion: walk to the square of the commanded colour, seen through the torso camera.

- :mod:`.layout`: seeded episode layouts (colour order, positions, spacing, start heading).
- :mod:`.controller`: demonstrations executed in MuJoCo by the holosoma walking policy.
- :mod:`.demos`: ``omg data perceptive-demos`` — the demonstration data set, resumable.
- :mod:`.evaluate`: ``omg eval --task perceptive-locomotion`` — closed-loop success rate with controls.

Everything here imports MuJoCo / onnxruntime lazily, inside the functions that need them.
"""
