"""First-party tracker plugins for OMG, registered through the ``omg_register_trackers`` hook exactly like
third-party ones (entry-point group ``"omg"``).

- :mod:`omg_trackers.holosoma`: the whole-body-tracking ONNX policies shipped in the PyPI package
  ``holosoma-inference`` (``pip install "omg[holosoma]"``).
"""
