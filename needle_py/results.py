"""What a run of the method produced: the candidates with their controllers, estimates and
validations, the chosen plan, timings and settings (:func:`needle_py.pipeline.plan_under_uncertainty`
makes it; :func:`needle_py.report.save_pipeline_result` writes it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .design import PlanController
from .montecarlo import MonteCarloResult
from .planning import Plan, PlanningResult
from .probability import ProbabilityResult
from .scene import Scene
from .simulator import Simulator

#: Fields of ``result.json`` (``candidates[i]`` entries in :data:`CANDIDATE_FIELDS`).
RESULT_FIELDS: dict[str, str] = {
    "format": "\"needle_py.result\", version 1",
    "scene": "name and fingerprint of the scene (sha256 of its canonical form)",
    "settings": "the arguments of the run: n_candidates, time_budget_s, seed, noise_model, sensor, "
                "mc_runs, validate_top, mc_mode, rigid_planning, refined, solver",
    "timings_s": "wall time per phase: planning, linearisation, design, estimation (truncated), baselines "
                 "(Boole and LQG-MP estimates), validation, total",
    "planning": "status (found / partial / no_plan), message, plans, tree_size, iterations, time_to_first_s",
    "candidates": "one entry per candidate plan, in the planner's order",
    "chosen": "index of the chosen plan (highest estimated probability), or null without plans",
    "ranking": "consistent (bool): the chosen plan's validated rate is at least every other validated "
               "candidate's within the 95% intervals; message: the same in words",
}
CANDIDATE_FIELDS: dict[str, str] = {
    "index": "position in the planner's list",
    "stages": "T, number of stages",
    "length_mm": "inserted length at the end, mm",
    "controls": "(T, 2) nominal controls: insertion mm, curvature command in [-1, 1]",
    "estimate": "truncated-Gaussian probability of success",
    "estimate_ms": "wall time of that estimate, ms",
    "target_factor": "Gaussian mass of the final tip inside the target",
    "boole": "Boole-bound estimate (the baseline)",
    "lqgmp": "LQG-MP chi-square estimate (the baseline)",
    "linearisation_s": "wall time of the plan's linearisation, s",
    "validation": "null, or success_rate, interval (95% Wilson), n_runs, counts (success, collided, "
                  "exited, missed), mode, seed, solver (condensed / full), fallbacks (runs that left the "
                  "condensed band and finished with full steps), band (dofs, nodes, nbytes, margin, radius)",
}


@dataclass(frozen=True)
class Candidate:
    """One candidate plan with its controller, estimates and (if validated) Monte-Carlo result."""

    index: int
    plan: Plan
    controller: PlanController = field(repr=False)
    estimate: ProbabilityResult = field(repr=False)
    baselines: dict[str, float]
    linearisation_s: float
    validation: MonteCarloResult | None = field(default=None, repr=False)

    @property
    def probability(self) -> float:
        return self.estimate.probability


@dataclass(frozen=True)
class PipelineResult:
    """Everything a run produced, enough to inspect it or run it again.

    Attributes
    ----------
    scene : Scene
    candidates : list of Candidate
    chosen : int or None
        Index into ``candidates`` of the plan with the highest estimated probability.
    planning : PlanningResult
    timings : dict
        Wall time per phase, s (keys as in :data:`RESULT_FIELDS`).
    settings : dict
        The arguments of the run.
    """

    scene: Scene
    candidates: list[Candidate]
    chosen: int | None
    planning: PlanningResult = field(repr=False)
    timings: dict[str, float]
    settings: dict[str, Any]
    simulator: Simulator = field(repr=False)

    @property
    def best(self) -> Candidate | None:
        return None if self.chosen is None else self.candidates[self.chosen]

    def ranking(self) -> tuple[bool, str]:
        """Whether the estimate ranked the validated candidates right (within the intervals)."""
        best = self.best
        if best is None or best.validation is None:
            return True, "no validated plan"
        lo = best.validation.interval[0]
        beaten = [c for c in self.candidates
                  if c is not best and c.validation is not None and c.validation.interval[1] < lo]
        others = [c for c in self.candidates if c is not best and c.validation is not None]
        # Mis-ranked: another validated candidate's rate is above the chosen one's, beyond both intervals.
        better = [c for c in others if c.validation.interval[0] > best.validation.interval[1]]
        if better:
            names = ", ".join(f"#{c.index} ({c.validation.success_rate:.3f})" for c in better)
            return False, (f"the estimate mis-ranked the plans: {names} validated above the chosen "
                           f"#{best.index} ({best.validation.success_rate:.3f}) beyond both intervals")
        if not others:
            return True, "only the chosen plan was validated"
        return True, (f"the chosen plan #{best.index} validated at least as well as the {len(others)} other "
                      f"validated candidates within the intervals ({len(beaten)} significantly worse)")
