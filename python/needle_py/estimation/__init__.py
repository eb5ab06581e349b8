"""A plan's probability of success without sampling: linearise the simulator along it, give it an
LQG controller, propagate its a-priori state distributions (LQG-MP) and integrate the truncated
Gaussians through the obstacle constraints and the target.

The stages in order, for a needle plan ``plan`` of a scene ``scene`` and its simulator ``sim``::

    lin = linearize(sim, plan)                        # Linearization: A, B, V, H, W per stage
    controller = design_controller(scene, lin)        # PlanController: LQG gains, a-priori laws
    result = plan_success_probability(scene, controller)   # ProbabilityResult
    result.probability

:mod:`.linearization` (finite differences, in Rust for the needle), :mod:`.lqg` and :mod:`.lqgmp`
(generic linear systems), :mod:`.controller` (where the needle's uncertainty meets them),
:mod:`.probability` (the truncated-Gaussian estimator, generic), :mod:`.constraints` (the needle's
obstacle half-planes and target mass).
"""

from .constraints import (
    NeedleConstraints,
    StageHalfPlanes,
    gaussian_mass_in_disc,
    gaussian_mass_in_polygon,
    needle_success_probability,
    plan_success_probability,
    target_mass,
)
from .constraints3 import NeedleConstraints3, gaussian_mass_in_ball, target_mass3
from .controller import (
    Covariances,
    PlanController,
    WorldObservation,
    covariances,
    design_controller,
    plan_id,
    system_covariances,
    uncertain_linearization,
    world_observation,
)
from .linearization import ACTUATION_NAMES, PERSISTENT_NAMES, Linearization, finite_differences, linearize
from .lqg import (
    KalmanGains,
    LinearModel,
    LqgController,
    LqrGains,
    QuadraticCost,
    check_linear_model,
    design_lqg,
    kalman_gains,
    lqr_gains,
    tissue_cost,
)
from .lqgmp import (
    APriori,
    ClosedLoop,
    UncertainLinearization,
    apriori,
    apriori_of,
    closed_loop,
    closed_loop_of,
    per_stage_model,
    persistent_model,
)
from .probability import (
    ConstraintFn,
    LinearGaussianLoop,
    ProbabilityResult,
    TargetMass,
    success_probability_linear,
    truncated_moments,
)

__all__ = [
    "ACTUATION_NAMES",
    "APriori",
    "ClosedLoop",
    "ConstraintFn",
    "Covariances",
    "KalmanGains",
    "LinearGaussianLoop",
    "LinearModel",
    "Linearization",
    "LqgController",
    "LqrGains",
    "NeedleConstraints",
    "NeedleConstraints3",
    "PERSISTENT_NAMES",
    "PlanController",
    "ProbabilityResult",
    "QuadraticCost",
    "StageHalfPlanes",
    "TargetMass",
    "UncertainLinearization",
    "WorldObservation",
    "apriori",
    "apriori_of",
    "check_linear_model",
    "closed_loop",
    "closed_loop_of",
    "covariances",
    "design_controller",
    "design_lqg",
    "finite_differences",
    "gaussian_mass_in_ball",
    "gaussian_mass_in_disc",
    "gaussian_mass_in_polygon",
    "kalman_gains",
    "linearize",
    "lqr_gains",
    "needle_success_probability",
    "per_stage_model",
    "persistent_model",
    "plan_id",
    "plan_success_probability",
    "success_probability_linear",
    "system_covariances",
    "target_mass",
    "target_mass3",
    "tissue_cost",
    "truncated_moments",
    "uncertain_linearization",
    "world_observation",
]
