"""Chance-constrained refinement of a plan's nominal controls by sequential convex programming, each
step a second-order-cone programme (clarabel)::

    result = refine(plan, sim)            # RefinementResult: the refined plan and each iteration
    result.plan, result.history

:mod:`.sequential_convex` holds the step programme, its trust region and the chance constraints.
"""

from .sequential_convex import (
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

__all__ = [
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
]
