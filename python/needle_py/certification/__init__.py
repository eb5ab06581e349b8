"""Certified success probabilities: an unbiased estimate with an honest interval from simulator runs
on chosen draws, the linear closed loop as a control variate on the same draws and importance
sampling toward its failure regions, in batches until the interval is as narrow as asked.

The stage after validation, for a plan with its controller::

    from needle_py.certification import CertificationSettings, certify
    c = certify(sim, plan, controller, CertificationSettings(half_width=0.01, seed=0))
    c.estimate, c.interval, c.runs, c.variance_reduction, c.ended
    c.statement()                                   # "success ≥ 0.912 at 95%"

:func:`linear_closed_loop` is the plan's linear closed loop on a run's standard normals (its
success rule the estimator's, its design points the proposal's centres).
"""

from .certify import (
    CERTIFICATION_METHODS,
    CertificationResult,
    CertificationSettings,
    MixtureProposal,
    certify,
    mixture_proposal,
)
from .linear import DesignPoint, LinearClosedLoop, linear_closed_loop

__all__ = [
    "CERTIFICATION_METHODS",
    "CertificationResult",
    "CertificationSettings",
    "DesignPoint",
    "LinearClosedLoop",
    "MixtureProposal",
    "certify",
    "linear_closed_loop",
    "mixture_proposal",
]
