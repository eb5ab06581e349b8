"""needle_py: steerable bevel-tip needle planning through deformable tissue under uncertainty.

The pipeline, one subpackage a stage, each importing only from those before it:

``tissue`` (scene, anatomy, FEM, simulator) → ``planning`` (RRT candidates) → ``estimation``
(linearisation, LQG, LQG-MP, the truncated-Gaussian success probability) → ``validation``
(closed-loop Monte Carlo) → ``refinement`` (chance-constrained SOCP) → ``pipeline`` (the method in
one call) → ``output`` (figures, report) → ``apps`` (experiments, CLI). ``contract`` is the
:class:`System` contract any simulator can meet; ``systems`` holds its implementations.

The whole method, on the default scene::

    from needle_py import PipelineSettings, Scene, plan_under_uncertainty
    result = plan_under_uncertainty(Scene.default(), PipelineSettings(seed=0))
    print(result.best.probability, result.best.validation)
"""

from __future__ import annotations

import logging

from ._util import startup  # noqa: F401  (first: the core's import-time check, see there)
from ._util.provenance import VERSION
from .contract import Outcome, System, check_system
from .estimation import (
    Linearization,
    PlanController,
    ProbabilityResult,
    design_controller,
    linearize,
    plan_success_probability,
)
from .output import save_pipeline_result
from .pipeline import (
    EvaluationSettings,
    PipelineResult,
    PipelineSettings,
    SystemPipelineSettings,
    evaluate_plans,
    plan_under_uncertainty,
)
from .planning import (
    Plan,
    PlannerSettings,
    PlanningResult,
    SystemPlannerSettings,
    plan_candidates,
    plan_system,
)
from .refinement import RefinementResult, RefinementSettings, refine
from .systems import NeedleSystem
from .tissue import Scene, Scene3, Simulator, State, load_label_slice, read_mesh, solve_static
from .validation import MonteCarloResult, monte_carlo

__version__ = VERSION

# A library's loggers say nothing until the application configures logging (the command line does).
logging.getLogger(__name__).addHandler(logging.NullHandler())


__all__ = [
    "EvaluationSettings",
    "Linearization",
    "MonteCarloResult",
    "NeedleSystem",
    "Outcome",
    "PipelineResult",
    "PipelineSettings",
    "Plan",
    "PlanController",
    "PlannerSettings",
    "PlanningResult",
    "ProbabilityResult",
    "RefinementResult",
    "RefinementSettings",
    "Scene",
    "Scene3",
    "Simulator",
    "State",
    "System",
    "SystemPipelineSettings",
    "SystemPlannerSettings",
    "check_system",
    "design_controller",
    "evaluate_plans",
    "linearize",
    "load_label_slice",
    "monte_carlo",
    "plan_candidates",
    "plan_success_probability",
    "plan_system",
    "plan_under_uncertainty",
    "read_mesh",
    "refine",
    "save_pipeline_result",
    "solve_static",
]
