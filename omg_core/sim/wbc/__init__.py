"""Whole-body control: the ``wbc`` tracker, a task-space inverse-dynamics QP on MuJoCo's model.

    from omg_core.sim import execute
    result = execute(motion.qpos, motion.fps, tracker="wbc")

See :mod:`omg_core.sim.wbc.tracker` and ``docs/physics.md``.
"""

from __future__ import annotations

from omg_core.sim.wbc.config import WBCConfig
from omg_core.sim.wbc.plan import ContactScheduleConfig, ReferencePlan, build_plan, contact_schedule
from omg_core.sim.wbc.problem import WholeBodyQP
from omg_core.sim.wbc.qp import SOLVERS, QPProblem, QPSolution, TaskSet, solve_qp
from omg_core.sim.wbc.robot import RobotIndex
from omg_core.sim.wbc.tracker import WBCTracker

__all__ = [
    "SOLVERS",
    "ContactScheduleConfig",
    "QPProblem",
    "QPSolution",
    "ReferencePlan",
    "RobotIndex",
    "TaskSet",
    "WBCConfig",
    "WBCTracker",
    "WholeBodyQP",
    "build_plan",
    "contact_schedule",
    "solve_qp",
]
