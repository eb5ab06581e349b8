"""Chance-constrained refinement of a plan's nominal controls by sequential convex programming, each
step a second-order-cone programme (clarabel)::

    result = refine(plan, sim)            # RefinementResult: the refined plan and each iteration
    result.plan, result.history

:mod:`.sequential_convex` holds the step programme, its trust region and the chance constraints;
:mod:`.sequential_convex3` the 3-D needle's (``refine3(plan, system)``): its half-spaces, ball target
and curvature disc, on the same programme and iteration.
"""

from .sequential_convex import (
    Ball,
    ChanceConstraints,
    DiscTarget,
    PolygonTarget,
    RefinementIteration,
    RefinementResult,
    RefinementSettings,
    StepProblem,
    StepProgramme,
    StepSolution,
    TrustRegion,
    chance_constraints,
    control_bounds,
    control_scale,
    control_sensitivities,
    nominal_outcome,
    refine,
    solve_step,
    step_programme,
    target_terms,
)
from .sequential_convex3 import (
    chance_constraints3,
    control_bounds3,
    control_scale3,
    nominal_outcome3,
    refine3,
    target_ball,
)

__all__ = [
    "Ball",
    "ChanceConstraints",
    "DiscTarget",
    "PolygonTarget",
    "RefinementIteration",
    "RefinementResult",
    "RefinementSettings",
    "StepProblem",
    "StepProgramme",
    "StepSolution",
    "TrustRegion",
    "chance_constraints",
    "control_bounds",
    "control_scale",
    "control_sensitivities",
    "nominal_outcome",
    "refine",
    "solve_step",
    "step_programme",
    "target_terms",
    "chance_constraints3",
    "control_bounds3",
    "control_scale3",
    "nominal_outcome3",
    "refine3",
    "target_ball",
]
