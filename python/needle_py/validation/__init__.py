"""Closed-loop Monte Carlo in the simulator: each run draws the uncertain parameters, noise and
start, runs the plan's LQG controller and records the outcome.

The stage after estimation, for a plan with its controller::

    mc = monte_carlo(sim, plan, controller, n_runs=2000, seed=0)   # MonteCarloResult
    mc.success_rate, mc.interval                                   # Wilson 95% interval

:func:`monte_carlo_many` runs several plans' requests (:class:`MonteCarloRequest`) on one executor in
chunks, with the same numbers at any thread, worker or chunk count; :func:`dask_executor` gives a
Dask cluster's executor for it.
"""

from .._util.cluster import dask_executor
from .montecarlo import MonteCarloRequest, MonteCarloResult, monte_carlo, monte_carlo_many, wilson_interval

__all__ = [
    "MonteCarloRequest",
    "dask_executor",
    "MonteCarloResult",
    "monte_carlo",
    "monte_carlo_many",
    "wilson_interval",
]
