"""What a run of the method produced: the candidates with their controllers, estimates and
validations, the chosen plan, timings and settings (:func:`needle_py.pipeline.workflow.plan_under_uncertainty`
makes it; :func:`needle_py.output.report.save_pipeline_result` writes it), for the needle or any
:class:`~needle_py.contract.System` (model §12). The needle-only fields are null for a System.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .._util.provenance import provenance
from .._util.sealed import Sealed
from ..certification.certify import CertificationResult
from ..contract import System
from ..estimation.controller import PlanController
from ..estimation.probability import ProbabilityResult
from ..planning.planner import Plan, PlanningResult
from ..tissue.scene import Scene
from ..tissue.simulator import Simulator
from ..validation.montecarlo import MonteCarloResult

#: Fields of ``result.json`` (``candidates[i]`` entries in :data:`CANDIDATE_FIELDS`).
RESULT_FIELDS: dict[str, str] = {
    "format": '"needle_py.result", version 1',
    "scene": "name and fingerprint of the scene (sha256 of its canonical form) and, for a needle scene, "
    "its definition (Scene.to_dict, what `needle-plan run --config` rebuilds it from); for a System "
    "the name and fingerprint of its ``scene`` attribute when it has them, else the system's class "
    "name and a null fingerprint",
    "provenance": "version (of needle_py), commit (of its git checkout, null when installed), python, "
    "command (the needle-plan command line as a list of words, null for a run from Python)",
    "system": "class name of the simulator: Simulator (the needle) or the System's",
    "settings": "what the run was asked for: dataclasses.asdict of its PipelineSettings / "
    "SystemPipelineSettings (EvaluationSettings for evaluate_plans), planner (the RRT's settings as run) "
    "and refinement nested, the sensor and validate_top as resolved, plus refined; the keys readers use: "
    "n_candidates, time_budget_s, seed, noise_model, sensor, mc_runs, validate_top, mc_mode, "
    "rigid_planning, refined, solver (these three null for a System; refined true or false for the 3-D "
    "needle), aim_inside for a needle scene, "
    "planner (max_iterations, max_stages, n_controls, min_final_distance, ... of the search)",
    "timings_s": "wall time per phase: planning, linearisation, design, estimation (truncated), baselines "
    "(Boole and LQG-MP estimates), certification, validation, total; refinement for a refined 3-D run "
    "(a 2-D run's refinement is in planning)",
    "planning": "status (found / partial / no_plan), message, plans, tree_size, iterations, time_to_first_s",
    "candidates": "one entry per candidate plan, in the planner's order",
    "chosen": "index of the chosen plan, or null without plans: the highest estimated probability, or "
    "with settings.choose_by = certified_lower the highest certified lower bound among the certified",
    "ranking": "consistent (bool): the chosen plan's validated rate is at least every other validated "
    "candidate's within the 95% intervals; message: the same in words",
}
CANDIDATE_FIELDS: dict[str, str] = {
    "index": "position in the planner's list",
    "stages": "T, number of stages",
    "length_mm": "inserted length at the end, mm (null for a System)",
    "controls": "(T, 2) nominal controls: insertion mm, curvature command in [-1, 1]; (T, n_u) for a System",
    "estimate": "truncated-Gaussian probability of success",
    "estimate_ms": "wall time of that estimate, ms",
    "target_factor": "Gaussian mass of the final tip inside the target",
    "boole": "Boole-bound estimate (the baseline)",
    "lqgmp": "LQG-MP chi-square estimate (the baseline)",
    "linearisation_s": "wall time of the plan's linearisation, s",
    "validation": "null, or success_rate, interval (95% Wilson), n_runs, counts (success, collided, "
    "exited, missed), mode, seed, solver (condensed / full), fallbacks (runs that left the "
    "condensed band and finished with full steps), band (dofs, nodes, nbytes, margin, radius); "
    "solver, fallbacks and band are null for a System",
    "certificate": "null, or estimate, interval (at confidence), standard_error, runs, batches, ended "
    "(reached: the requested width; budget: the run budget ran out first), method, "
    "variance_reduction (against plain Monte Carlo on as many runs; null when it says nothing: the "
    "estimate >= 1 or <= 0, or its variance 0), variance_reduction_note (why it is null, else empty), "
    "linear_samples (the linear runs of control_mean; 0 without the control variate), "
    "failure_bound (null, or the exact bound on the failure probability the interval [1 - bound, 1] "
    "is when the runs stopped on few failures), "
    "effective_sample_size, control_mean (null without the control variate), "
    "confidence, statement (success >= p at 95%), settings (the CertificationSettings as run)",
}


@dataclass(frozen=True)
class Candidate(Sealed):
    """One candidate plan with its controller, estimates, (if validated) Monte-Carlo result and (if
    certified) certificate."""

    index: int
    plan: Plan
    controller: PlanController = field(repr=False)
    estimate: ProbabilityResult = field(repr=False)
    baselines: dict[str, float]
    linearisation_s: float
    validation: MonteCarloResult | None = field(default=None, repr=False)
    certificate: CertificationResult | None = field(default=None, repr=False)

    @property
    def probability(self) -> float:
        return self.estimate.probability


@dataclass(frozen=True)
class PipelineResult(Sealed):
    """Everything a run produced, enough to inspect it or run it again.

    Attributes
    ----------
    scene : Scene, or a System's ``scene`` attribute (None without one)
    candidates : list of Candidate
    chosen : int or None
        Index into ``candidates`` of the chosen plan: the highest estimated probability, or the
        highest certified lower bound (``settings["choose_by"]``).
    planning : PlanningResult
    timings : dict
        Wall time per phase, s (keys as in :data:`RESULT_FIELDS`).
    settings : dict
        The arguments of the run.
    simulator : Simulator or System
        What the plans were made, estimated and validated in.
    provenance : dict
        Where the run came from (:func:`~needle_py._util.provenance.provenance`; keys as in
        :data:`RESULT_FIELDS`).
    """

    scene: Scene | Any | None
    candidates: list[Candidate]
    chosen: int | None
    planning: PlanningResult = field(repr=False)
    timings: dict[str, float]
    settings: dict[str, Any]
    simulator: Simulator | System = field(repr=False)
    provenance: dict[str, Any] = field(default_factory=provenance, repr=False)

    @property
    def needle(self) -> bool:
        """Whether this is a run of the needle simulator (else of a System on the generic paths)."""
        return isinstance(self.simulator, Simulator)

    def scene_identity(self) -> tuple[str, str | None]:
        """(name, fingerprint) of the scene: the needle's; a System's ``scene`` attribute when it has
        a ``name`` and a ``fingerprint()``; else the system's class name and None."""
        scene = self.scene
        if (
            scene is not None
            and isinstance(getattr(scene, "name", None), str)
            and callable(getattr(scene, "fingerprint", None))
        ):
            return scene.name, str(scene.fingerprint())
        return type(self.simulator).__name__, None

    @property
    def best(self) -> Candidate | None:
        """The candidate with the highest estimated probability, or None when planning found no plan
        (``planning.message`` says why): check it before reading ``best.probability``."""
        return None if self.chosen is None else self.candidates[self.chosen]

    @property
    def validated(self) -> list[Candidate]:
        """The candidates validated by Monte Carlo (empty when none was: no plan, or ``mc_runs`` 0)."""
        return [c for c in self.candidates if c.validation is not None]

    def ranking(self) -> tuple[bool, str]:
        """Whether the estimate ranked the validated candidates right (within the intervals); False,
        with the reason, when nothing was validated: there is no ranking to trust."""
        best = self.best
        if best is None:
            return False, f"no plan was validated: {self.planning.message}"
        if best.validation is None:
            return False, "no plan was validated (no Monte-Carlo runs)"
        lo = best.validation.interval[0]
        beaten = [
            c
            for c in self.candidates
            if c is not best and c.validation is not None and c.validation.interval[1] < lo
        ]
        others = [(c, c.validation) for c in self.candidates if c is not best and c.validation is not None]
        # Mis-ranked: another validated candidate's rate is above the chosen one's, beyond both intervals.
        better = [(c, v) for c, v in others if v.interval[0] > best.validation.interval[1]]
        if better:
            names = ", ".join(f"#{c.index} ({v.success_rate:.3f})" for c, v in better)
            return False, (
                f"the estimate mis-ranked the plans: {names} validated above the chosen "
                f"#{best.index} ({best.validation.success_rate:.3f}) beyond both intervals"
            )
        if not others:
            return True, "only the chosen plan was validated"
        return True, (
            f"the chosen plan #{best.index} validated at least as well as the {len(others)} other "
            f"validated candidates within the intervals ({len(beaten)} significantly worse)"
        )
