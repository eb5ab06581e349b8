"""What a run of the method is asked for, one frozen dataclass per entry point, each default defined
here once and checked on construction (a ValueError naming the field):

- :class:`EvaluationSettings` for :func:`~needle_py.pipeline.workflow.evaluate_plans` (plans made
  elsewhere, the needle or any System);
- :class:`PipelineSettings` for :func:`~needle_py.pipeline.workflow.plan_under_uncertainty` on a
  needle :class:`~needle_py.tissue.scene.Scene`, with its :class:`~needle_py.planning.planner.PlannerSettings`;
- :class:`SystemPipelineSettings` for the same on any :class:`~needle_py.contract.System`, with its
  :class:`~needle_py.planning.planner.SystemPlannerSettings` and none of the needle's options.

``result.json`` records them (:func:`dataclasses.asdict`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .._util.arrays import integer, real_number, seed_of
from .._util.choices import (
    DEFAULT_SENSOR,
    NOISE_MODELS,
    SENSORS,
    SOLVERS,
    NoiseModel,
    Sensor,
    Solver,
    check_choice,
)
from .._util.sealed import Sealed
from ..certification.certify import CertificationSettings
from ..planning.planner import PlannerSettings, SystemPlannerSettings
from ..refinement.sequential_convex import RefinementSettings
from ..validation.montecarlo import MAX_RUNS


def _flag(name: str, value: Any) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: must be True or False, got {value!r}")


#: How the chosen plan is chosen: the highest truncated estimate, or the highest certified lower
#: bound among the certified candidates.
CHOICE_RULES = ("estimate", "certified_lower")


@dataclass(frozen=True, kw_only=True)
class _Estimation(Sealed):
    """The options every entry point shares (documented by each subclass)."""

    noise_model: NoiseModel = "persistent"
    mc_runs: int = 2000
    mc_mode: NoiseModel = "persistent"
    progress: bool = False
    certify: CertificationSettings | None = None
    certify_top: int = 1
    choose_by: str = "estimate"

    def __post_init__(self) -> None:
        check_choice("noise_model", self.noise_model, NOISE_MODELS)
        check_choice("mc_mode", self.mc_mode, NOISE_MODELS)
        integer("mc_runs", self.mc_runs, minimum=0, maximum=MAX_RUNS)
        _flag("progress", self.progress)
        if self.certify is not None and not isinstance(self.certify, CertificationSettings):
            raise ValueError(
                f"certify: expected CertificationSettings or None, got {type(self.certify).__name__}"
            )
        integer("certify_top", self.certify_top, minimum=1)
        check_choice("choose_by", self.choose_by, CHOICE_RULES)
        if self.choose_by == "certified_lower":
            if self.certify is None:
                raise ValueError("certify: choose_by='certified_lower' needs CertificationSettings")
            if self.certify_top < 2:
                raise ValueError(
                    "certify_top: choose_by='certified_lower' chooses among the certified candidates; "
                    f"certify at least 2, got {self.certify_top}"
                )

    def _resolve_certify(self, seed: int, solver: Solver | None) -> None:
        """``certify`` as the candidates are certified with: seeded by ``seed``, its draws of s_p by
        ``mc_mode`` and (needle) its tissue solve by ``solver``, so that each has one home; checked."""
        if self.certify is not None:
            resolved = replace(
                self.certify,
                seed=seed,
                mode=self.mc_mode,
                solver=self.certify.solver if solver is None else solver,
            )
            object.__setattr__(self, "certify", resolved.checked())


@dataclass(frozen=True, kw_only=True)
class EvaluationSettings(_Estimation):
    """How :func:`~needle_py.pipeline.workflow.evaluate_plans` assesses given plans and validates them.

    Attributes
    ----------
    noise_model : {"persistent", "per_stage"}
        Model the controllers and the estimates are built on.
    sensor : str, optional
        The needle's "world" or "tissue" (None: :data:`~needle_py._util.choices.DEFAULT_SENSOR`); one of
        ``system.sensors`` for a System (None: the first). Checked against the simulator when run.
    mc_runs : int
        Closed-loop runs per validated plan, >= 0 (0: no validation).
    validate_top : int, optional
        How many of the best-estimated plans to validate, >= 0 (None: all).
    mc_mode : {"persistent", "per_stage"}
        How the Monte Carlo draws the persistent parameters.
    seed : int
        Seed of the Monte-Carlo runs, >= 0.
    solver : {"condensed", "full"}, optional
        Needle only (None: "condensed"). How the validation's Monte Carlo solves the tissue
        (model §11; equal to round-off); given for a System, a ValueError.
    progress : bool
        Show progress bars on stderr.
    certify, certify_top, choose_by
        As in :class:`PipelineSettings` (``certify`` seeded by ``seed``); for a System as in
        :class:`SystemPipelineSettings`.
    """

    sensor: str | None = None
    validate_top: int | None = None
    seed: int = 1
    solver: Solver | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.validate_top is not None:
            integer("validate_top", self.validate_top, minimum=0)
        seed_of(self.seed)
        if self.solver is not None:
            check_choice("solver", self.solver, SOLVERS)
        self._resolve_certify(self.seed, self.solver)


@dataclass(frozen=True, kw_only=True)
class _Pipeline(_Estimation):
    """The options both pipelines share (documented by each subclass)."""

    n_candidates: int = 20
    time_budget_s: float | None = 60.0
    seed: int = 0
    validate_top: int = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        integer("n_candidates", self.n_candidates, minimum=1)
        if self.time_budget_s is not None:  # None: the planner's max_iterations alone (checked there)
            budget = real_number("time_budget_s", self.time_budget_s)
            if not budget > 0:
                raise ValueError(f"time_budget_s: must be a positive number of seconds, got {budget:g}")
            object.__setattr__(self, "time_budget_s", budget)  # recorded as a float, as before
        seed_of(self.seed)
        integer("validate_top", self.validate_top, minimum=0)
        if self.mc_runs > 0 and self.validate_top < 1:
            raise ValueError("validate_top: must be >= 1 when mc_runs > 0")

    def evaluation(self, sensor: str | None, solver: Solver | None = None) -> EvaluationSettings:
        """The :class:`EvaluationSettings` of the candidates: these options, the Monte Carlo seeded
        by ``seed + 1``."""
        return EvaluationSettings(
            noise_model=self.noise_model,
            sensor=sensor,
            mc_runs=self.mc_runs,
            validate_top=self.validate_top,
            mc_mode=self.mc_mode,
            seed=self.seed + 1,
            solver=solver,
            progress=self.progress,
            certify=self.certify,
            certify_top=self.certify_top,
            choose_by=self.choose_by,
        )


@dataclass(frozen=True, kw_only=True)
class PipelineSettings(_Pipeline):
    """What :func:`~needle_py.pipeline.workflow.plan_under_uncertainty` is asked for on a needle Scene.

    Attributes
    ----------
    n_candidates : int
        Distinct candidate plans wanted from the RRT, >= 1 (the planner's ``n_plans``).
    time_budget_s : float, optional
        Planner's wall-time budget, s, > 0; None: no wall-clock limit, the search ends on
        ``planner.max_iterations`` (required then), the same work on any machine.
    seed : int
        Seeds the planner, >= 0; the Monte-Carlo runs use ``seed + 1``.
    noise_model : {"persistent", "per_stage"}
        Model the controller and the estimate are built on.
    sensor : {"world", "tissue"}
        The needle's imaging (default :data:`~needle_py._util.choices.DEFAULT_SENSOR`).
    mc_runs : int
        Closed-loop runs per validated plan, >= 0 (0: no validation).
    validate_top : int
        How many of the best-estimated candidates to validate, >= 0 (>= 1 when mc_runs > 0).
    mc_mode : {"persistent", "per_stage"}
        How the Monte Carlo draws the persistent parameters.
    rigid_planning : bool
        Plan, linearise and estimate in rigid tissue (the baseline that ignores deformation); the
        validation still runs in the deforming tissue.
    solver : {"condensed", "full"}
        How the validation's Monte Carlo solves the tissue (model §11; equal to round-off). The
        search's own is ``planner.solver``.
    aim_inside : bool
        Deepen the plans into the target (:attr:`~needle_py.planning.planner.PlannerSettings.aim_inside`,
        whose default this is).
    refinement : RefinementSettings, optional
        Refine every candidate before it is assessed
        (:func:`~needle_py.refinement.sequential_convex.refine` with these settings, in the planning
        model); None: no refinement.
    progress : bool
        Show progress bars (the planner's too) on stderr.
    certify : CertificationSettings, optional
        Certify the ``certify_top`` best-estimated candidates with
        :func:`~needle_py.certification.certify` (an unbiased estimate with its interval, from
        simulator runs in batches until the interval is as narrow as asked or the run budget ends);
        its ``seed``, ``mode`` and ``solver`` are replaced by ``seed + 1`` (the Monte Carlo's),
        ``mc_mode`` and ``solver``. None: no certificates.
    certify_top : int
        How many of the best-estimated candidates to certify, >= 1 (default 1: the chosen plan).
    choose_by : {"estimate", "certified_lower"}
        Choose the plan with the highest truncated estimate, or among the certified candidates the
        one with the highest certified lower bound (needs ``certify``; with ``certify_top`` > 1 it
        can choose another plan than the estimate would).
    planner : PlannerSettings, optional
        The RRT's other options (None: :class:`~needle_py.planning.planner.PlannerSettings`' defaults).
        Its ``n_plans``, ``time_budget_s``, ``aim_inside`` and ``progress`` are replaced by the fields
        above, so that each has one home; after construction ``planner`` is the settings the search runs
        with.
    """

    planner: PlannerSettings | None = None
    sensor: Sensor = DEFAULT_SENSOR
    rigid_planning: bool = False
    solver: Solver = "condensed"
    aim_inside: bool = PlannerSettings.aim_inside
    refinement: RefinementSettings | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("sensor", self.sensor, SENSORS)
        check_choice("solver", self.solver, SOLVERS)
        _flag("rigid_planning", self.rigid_planning)
        _flag("aim_inside", self.aim_inside)
        self._resolve_certify(self.seed + 1, self.solver)
        if self.refinement is not None and not isinstance(self.refinement, RefinementSettings):
            raise ValueError(
                f"refinement: expected RefinementSettings or None, got {type(self.refinement).__name__}"
            )
        planner = self.planner
        if planner is not None and not isinstance(planner, PlannerSettings):
            raise ValueError(
                f"planner: expected PlannerSettings (a needle Scene), got {type(planner).__name__}"
            )
        base = planner if planner is not None else PlannerSettings(self.n_candidates, self.time_budget_s)
        resolved = replace(
            base,
            n_plans=self.n_candidates,
            time_budget_s=self.time_budget_s,
            aim_inside=self.aim_inside,
            progress=self.progress,
        )
        object.__setattr__(self, "planner", resolved)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> PipelineSettings:
        """The settings a needle run's ``result.json`` records under ``settings``
        (:func:`dataclasses.asdict` of these, plus ``refined``, which ``refinement`` says again):
        what ``needle-plan run --config`` repeats. A key that is not a field is a ValueError naming it."""
        if not isinstance(record, Mapping):
            raise ValueError(f"settings: expected a table of settings, got {type(record).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        for key in record:
            if key not in fields | {"refined"}:
                raise ValueError(f"settings.{key}: not a setting of {cls.__name__}")
        given = {k: v for k, v in record.items() if k in fields}
        tables: tuple[tuple[str, type], ...] = (
            ("planner", PlannerSettings),
            ("refinement", RefinementSettings),
            ("certify", CertificationSettings),
        )
        for key, kind in tables:
            table = given.get(key)
            if table is not None:
                if not isinstance(table, Mapping):
                    raise ValueError(f"settings.{key}: expected a table, got {type(table).__name__}")
                known = {f.name for f in dataclasses.fields(kind)}
                unknown = sorted(set(table) - known)
                if unknown:
                    raise ValueError(f"settings.{key}.{unknown[0]}: not a setting of {kind.__name__}")
                missing = [
                    f.name
                    for f in dataclasses.fields(kind)
                    if f.name not in table
                    and f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING
                ]
                if missing:
                    raise ValueError(f"settings.{key}.{missing[0]}: missing")
                given[key] = kind(**table)
        return cls(**given)


@dataclass(frozen=True, kw_only=True)
class SystemPipelineSettings(_Pipeline):
    """What :func:`~needle_py.pipeline.workflow.plan_under_uncertainty` is asked for on a System
    (model §12): the needle's options are not here.

    Attributes
    ----------
    n_candidates, time_budget_s, seed, noise_model, mc_runs, validate_top, mc_mode, progress
        As in :class:`PipelineSettings` (the candidates planned by
        :func:`~needle_py.planning.planner.plan_system`).
    sensor : str, optional
        One of ``system.sensors`` (None: the first); checked when run.
    planner : SystemPlannerSettings, optional
        The RRT's settings (None: ``SystemPlannerSettings()``); its ``n_plans`` and ``time_budget_s``
        are replaced by ``n_candidates`` and ``time_budget_s``, so that each has one home. After
        construction ``planner`` is the settings the search runs with.
    certify, certify_top, choose_by
        As in :class:`PipelineSettings` (``certify`` seeded by ``seed + 1``; its ``solver`` does not
        apply). A System with its own ``draw_run`` is certified only if it maps standard normals
        itself (``draws_from_normals`` and ``draw_factors``, :class:`~needle_py.contract.System`);
        else a ValueError naming ``certify`` when run.
    """

    planner: SystemPlannerSettings | None = None
    sensor: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self._resolve_certify(self.seed + 1, None)
        planner = self.planner
        if planner is not None and not isinstance(planner, SystemPlannerSettings):
            raise ValueError(f"planner: expected SystemPlannerSettings, got {type(planner).__name__}")
        base = planner if planner is not None else SystemPlannerSettings()
        resolved = replace(base, n_plans=self.n_candidates, time_budget_s=self.time_budget_s)
        object.__setattr__(self, "planner", resolved)


def foreign_field(settings: _Pipeline, expected: type[_Pipeline]) -> str:
    """The first field of ``settings`` that ``expected`` does not take (or takes of another type, like
    ``planner``) and that is not at its default: what a ValueError names when the settings of one
    kind of problem are given for the other; "settings" when every such field is at its default."""
    others = {f.name for f in dataclasses.fields(expected)} - {"planner"}
    shared = {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings) if f.name in others}
    shared.pop("sensor", None)
    default = type(settings)(**shared)
    # planner last: it holds copies of aim_inside and the like, which name themselves first.
    names = sorted(
        (f.name for f in dataclasses.fields(settings) if f.name not in others), key="planner".__eq__
    )
    for name in names:
        if getattr(settings, name) != getattr(default, name):
            return name
    return "settings"
