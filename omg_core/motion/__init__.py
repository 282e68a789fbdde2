"""G1 embodiment, batched FK, rotations, 125-D features, normalization and motion IO."""
