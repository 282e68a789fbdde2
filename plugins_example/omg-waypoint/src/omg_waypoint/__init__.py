"""``omg-waypoint``: an OMG modality plugin for root-path / waypoint commands.

Per future frame: where the pelvis should be on the ground and (optionally)
which way it should face, with a per-frame mask, so sparse waypoints work (a
single end point, keyframes, or a dense path). Install the package and OMG
finds it through the ``omg`` entry point group (``waypoint = "omg_waypoint"``)::

    pip install ./plugins_example/omg-waypoint
    omg plugins list                       # shows "waypoint"
    omg finetune --modality waypoint --from RUN --data DATASET --out RUN2
    omg generate --model RUN2 --waypoint path.json --render walk.gif

This module is the plugin: its ``omg_register_modalities`` hook registers one
:class:`WaypointSpec`. See README.md next to pyproject.toml.
"""

from __future__ import annotations

from omg_core.plugins import hookimpl
from omg_waypoint.config import WaypointConfig
from omg_waypoint.spec import WaypointEncoder, WaypointSpec, derived_waypoint_mask
from omg_waypoint.waypoints import (
    FEATURE_DIM,
    Waypoints,
    canonical_waypoint_features,
    load_waypoints,
    waypoint_features,
)

__all__ = [
    "FEATURE_DIM",
    "WaypointConfig",
    "WaypointEncoder",
    "WaypointSpec",
    "Waypoints",
    "canonical_waypoint_features",
    "derived_waypoint_mask",
    "load_waypoints",
    "omg_register_modalities",
    "waypoint_features",
]


@hookimpl
def omg_register_modalities(register):
    """Register the ``waypoint`` modality (one spec instance; it holds no state)."""
    register(WaypointSpec())
