"""The whole method in one call: plan candidates, linearise each, give it an LQG controller,
estimate its probability of success, choose the best and validate it by closed-loop Monte Carlo::

    result = plan_under_uncertainty(Scene.default(), PipelineSettings(seed=0))   # PipelineResult
    result.best.probability, result.best.validation

:func:`plan_under_uncertainty3` runs the method on a 3-D needle scene (a ``Scene3``, through the 3-D
needle as a System); :func:`evaluate_plans` runs the same stages on plans made elsewhere; :class:`PipelineResult` and its
:class:`Candidate` rows are what a run produced (``results``).
"""

from .results import CANDIDATE_FIELDS, RESULT_FIELDS, Candidate, PipelineResult
from .settings import EvaluationSettings, PipelineSettings, SystemPipelineSettings
from .workflow import (
    assess_plan,
    evaluate_plans,
    plan_under_uncertainty,
    plan_under_uncertainty3,
    rebase,
    warn_beyond_small_displacement,
)

__all__ = [
    "CANDIDATE_FIELDS",
    "Candidate",
    "EvaluationSettings",
    "PipelineResult",
    "PipelineSettings",
    "RESULT_FIELDS",
    "SystemPipelineSettings",
    "assess_plan",
    "evaluate_plans",
    "plan_under_uncertainty",
    "plan_under_uncertainty3",
    "rebase",
    "warn_beyond_small_displacement",
]
