"""Support polygons on the floor: convex hulls of sole corners, containment with a margin, clamping.

The whole-body controller keeps its centre-of-mass target inside the
robot's support (a reference whose CoM is past the robot's feet — because
the robot stepped shorter, or not at all — would otherwise pull it over),
and lifts a loaded foot only once its capture point is over the other sole.
"""

from __future__ import annotations

import numpy as np

__all__ = ["convex_hull", "polygon_margin", "clamp_to_polygon"]


def convex_hull(points: np.ndarray) -> np.ndarray:
    """(M, 2) counter-clockwise hull of (N, 2) points (Andrew's monotone chain; collinear points dropped)."""
    pts = np.unique(np.asarray(points, dtype=np.float64)[:, :2], axis=0)
    if len(pts) <= 2:
        return pts

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def polygon_margin(polygon: np.ndarray, point: np.ndarray) -> float:
    """Signed distance (m) from ``point`` (2,) to the boundary of a CCW convex polygon: > 0 inside."""
    if len(polygon) < 3:
        return -float(np.min(np.linalg.norm(polygon - point[:2], axis=1))) if len(polygon) else -np.inf
    edges = np.roll(polygon, -1, axis=0) - polygon  # (M, 2)
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)  # inward for CCW
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return float(np.min(np.sum((point[:2] - polygon) * normals, axis=1)))


def _closest_on_boundary(polygon: np.ndarray, point: np.ndarray) -> np.ndarray:
    best, best_distance = polygon[0], np.inf
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        edge = b - a
        length2 = float(edge @ edge)
        t = 0.0 if length2 == 0 else float(np.clip((point - a) @ edge / length2, 0.0, 1.0))
        candidate = a + t * edge
        distance = float(np.linalg.norm(point - candidate))
        if distance < best_distance:
            best, best_distance = candidate, distance
    return best


def clamp_to_polygon(polygon: np.ndarray, point: np.ndarray, margin: float) -> np.ndarray:
    """``point`` (2,) moved, if needed, to at least ``margin`` inside a convex polygon (toward its centroid
    when the polygon is thinner than twice the margin)."""
    point = np.asarray(point[:2], dtype=np.float64)
    if len(polygon) == 0:
        return point
    centroid = polygon.mean(axis=0)
    if len(polygon) < 3:
        return centroid if len(polygon) == 1 else _closest_on_boundary(polygon, point)
    if polygon_margin(polygon, point) >= margin:
        return point
    boundary = _closest_on_boundary(polygon, point)
    inward = centroid - boundary
    depth = float(np.linalg.norm(inward))
    if depth <= margin:
        return centroid
    candidate = boundary + inward * (margin / depth)
    # The step toward the centroid may not reach `margin` from every edge near a corner; a few more do.
    for _ in range(4):
        if polygon_margin(polygon, candidate) >= margin * 0.999:
            break
        candidate = candidate + (centroid - candidate) * 0.25
    return candidate
