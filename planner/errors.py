"""The planner's refusals, light to import (no scipy): what the rig catches.

``RevisionError``: some discretised points cannot be brought inside the
criterion box (planner/criterion.py).  ``PlanInfeasible`` (a RevisionError):
the plan asks for more than the machine can do, a failing check
(planner/plan.py ``require_feasible``); its message names the points,
angles and limits.
"""

from __future__ import annotations


class RevisionError(RuntimeError):
    """Some discretised points cannot be brought inside the criterion box."""

    def __init__(self, message: str, points: list[int], partial=None):
        super().__init__(message)
        self.points = points
        #: (s, revisions, passes) of the revision as far as it got, or None
        self.partial = partial


class PlanInfeasible(RevisionError):
    """The plan asks for more than the machine can do (a failing check)."""
