"""``needle-plan``: the command line. User errors exit with code 2 and a one-line message.

A command prints its result (the chosen plan, the files written) on stdout; what it does on the way
is logged through the package's module loggers, which :func:`console_logging` shows: INFO messages on
stdout as plain lines, warnings and errors on stderr as ``needle-plan: warning: ...``; ``--quiet``
keeps the errors and the result, ``-v`` adds the DEBUG messages (on stderr, with their logger).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import logging
import math
import os
import sys
import tempfile
import warnings
from collections.abc import Iterable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, NoReturn, cast

import numpy as np

import needle_py._core as _core

from .._util.choices import LOOPS, SENSORS
from ..tissue.scene import Scene

log = logging.getLogger(__name__)


class UserError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """ " (did you mean 'x'?)" for the choice nearest a misspelt ``word``, or "" when none is near."""
    near = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {near[0]!r}?)" if near else ""


class _Parser(argparse.ArgumentParser):
    """argparse with abbreviated options refused (``--n-plan 2`` is not ``--n-plans 2``), a "did you
    mean" for a misspelt subcommand, choice or option, and its errors in one line, exit code 2."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        if action.choices is not None and value not in action.choices:
            choices = ", ".join(map(str, action.choices))
            raise argparse.ArgumentError(
                action,
                f"invalid choice: {value!r}{did_you_mean(str(value), action.choices)}; choose from {choices}",
            )

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        # Every parser of the command line refuses what it does not know, a subcommand's parser
        # too: only it knows its options, so only it can suggest one.
        parsed, extras = super().parse_known_args(args, namespace)
        if extras:
            options = [o for a in self._actions for o in a.option_strings]
            word = extras[0]
            if word.startswith("-"):
                self.error(f"unrecognized option {word}{did_you_mean(word.split('=')[0], options)}")
            self.error(f"unrecognized argument {word!r}")
        return parsed, extras

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def _load_scene(arg: str | None) -> Scene:
    if arg is None:
        return Scene.default()
    path = Path(arg)
    if path.suffix != ".toml" and not path.exists():
        from ..tissue.scene import builtin_scene_names

        names = builtin_scene_names()
        if arg not in names:
            raise UserError(
                f"no built-in scene {arg!r}{did_you_mean(arg, names)}; built-in: {', '.join(names)}, "
                "or give a .toml file"
            )
        return Scene.builtin(arg)  # a built-in scene by name, e.g. "walled"
    if not path.is_file():
        raise UserError(f"scene file not found: {arg}")
    return Scene.from_toml(path)


def _scene_argument(args: argparse.Namespace) -> str | None:
    """The scene of ``evaluate`` and ``experiment``: their positional SCENE, or the ``--scene`` they
    took before it (still accepted, with a deprecation warning)."""
    old = getattr(args, "scene_option", None)
    if old is None:
        return args.scene
    if args.scene is not None:
        raise UserError("--scene: give the scene once, as the positional argument")
    log.warning(
        "--scene is deprecated; give the scene as the positional argument (needle-plan %s ... %s)",
        args.command,
        old,
    )
    return str(old)


def _load_any_scene(arg: str | None) -> Any:
    """A 2-D :class:`Scene` as :func:`_load_scene` reads it, or a :class:`Scene3` (a 3-D file,
    ``dimension = 3``, or a built-in 3-D scene's name)."""
    from ..tissue.scene3 import Scene3, builtin_scene3_names, load_scene

    if (
        arg is not None
        and Path(arg).suffix != ".toml"
        and not Path(arg).exists()
        and arg in builtin_scene3_names()
    ):
        return Scene3.builtin(arg)
    if arg is not None and Path(arg).is_file():
        return load_scene(arg)
    return _load_scene(arg)


def _load_controls(path_arg: str, width: int = 2) -> np.ndarray:
    path = Path(path_arg)
    if not path.is_file():
        raise UserError(f"controls file not found: {path_arg}")
    try:
        controls = (
            np.load(path)
            if path.suffix == ".npy"
            else np.loadtxt(path, delimiter=None if path.suffix != ".csv" else ",", ndmin=2)
        )
    except Exception as err:
        raise UserError(f"{path_arg}: cannot read controls ({err})") from None
    if controls.ndim != 2 or controls.shape[1] != width or len(controls) == 0:
        what = "(insertion mm, curvature command)" if width == 2 else "(insertion mm, c1, c2)"
        raise UserError(f"{path_arg}: controls must be T rows of {what}, got shape {controls.shape}")
    return controls


def straight_insertion(scene: Scene, step: float = 2.0) -> np.ndarray:
    """Straight controls (c = 0) of ``step`` mm per stage, as deep as the target's far side."""
    n = scene.needle
    depth = float(np.dot(scene.target.centroid - n.entry, n.direction)) + (scene.target.radius or 0.0)
    stages = max(1, math.ceil(depth / step))
    return np.tile([step, 0.0], (stages, 1))


#: Directories this run created, removed again (when still empty) if the command fails.
_created_dirs: list[Path] = []


def _probe_writable(directory: Path, shown: str, option: str) -> None:
    """Create and delete a file in ``directory``: the only test that holds for root too (os.access
    says yes on a read-only file system)."""
    try:
        with tempfile.TemporaryFile(dir=directory, prefix=".needle-probe-"):
            pass
    except OSError as err:
        raise UserError(f"{option}: cannot write into {shown}: {err.strerror or err}") from None


def _output_dir(arg: str, option: str = "--out", pipeline: bool = False) -> Path:
    """Create the output directory and check it is writable, before any long work; with
    ``pipeline``, also that no file a pipeline run writes there exists as a directory. Directories
    created here are removed again if the command fails and leaves them empty."""
    out = Path(arg)
    try:
        # Path.exists raises for a name too long (ENAMETOOLONG), like mkdir.
        missing = [p for p in (out, *out.parents) if not p.exists()]
    except OSError as err:
        raise UserError(f"{option}: cannot create output directory {arg}: {err.strerror or err}") from None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _created_dirs.extend(p for p in reversed(missing) if p.is_dir())
        raise UserError(f"{option}: cannot create output directory {arg}: {err.strerror or err}") from None
    _created_dirs.extend(reversed(missing))
    if not out.is_dir():
        raise UserError(f"{option}: not a directory: {arg}")
    _probe_writable(out, arg, option)
    if pipeline:
        from ..output.report import check_output_names

        try:
            check_output_names(out)
        except ValueError as err:
            raise UserError(f"{option}: {err}") from None
    return out


def _remove_created_dirs() -> None:
    """Remove the (still empty) directories this run created, deepest first."""
    for d in reversed(_created_dirs):
        try:
            d.rmdir()
        except OSError:
            pass  # not empty, or already gone: leave it
    _created_dirs.clear()


def _output_file(arg: str, suffix: str, option: str) -> Path:
    """Check an output file's name and that its directory exists and is writable, before any
    long work."""
    out = Path(arg)
    if out.suffix != suffix:
        raise UserError(f"{option}: expected a file name ending in {suffix}, got {arg}")
    parent = out.parent
    if not parent.is_dir():
        raise UserError(f"{option}: directory of {arg} does not exist: {parent}")
    if out.is_dir():
        raise UserError(f"{option}: is a directory: {arg}")
    _probe_writable(parent, f"{parent} (for {arg})", option)
    return out


def _save(result: Any, out: Path) -> None:
    try:
        from ..output.report import save_pipeline_result

        files = save_pipeline_result(result, out)
    except OSError as err:
        raise UserError(f"cannot write into {out}: {err.strerror or err}") from None
    print(f"report: {files['report']}")
    log.info("files: %s", ", ".join(sorted(p.name for p in files.values())))


def _summary(result: Any) -> None:
    best = result.best
    log.info(
        "%d candidates in %.1f s (planning %.1f s, validation %.1f s)",
        len(result.candidates),
        result.timings["total"],
        result.timings["planning"],
        result.timings["validation"],
    )
    log.debug("timings, s: %s", ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items()))
    if best is None:
        print(f"no plan reached the target ({result.planning.message}); nothing was validated")
        return
    v = best.validation
    print(
        f"chosen plan #{best.index}: estimated probability of success {best.probability:.3f}"
        + (
            f", Monte Carlo {v.success_rate:.3f} [{v.interval[0]:.3f}, {v.interval[1]:.3f}] over {v.n_runs} runs"
            if v is not None
            else ""
        )
    )
    cert = best.certificate
    if cert is not None:
        print(
            f"certified: {cert.statement()}, interval [{cert.interval[0]:.3f}, "
            f"{cert.interval[1]:.3f}] over {cert.runs} simulator runs"
            + ("" if cert.ended == "reached" else " (run budget spent before the requested width)")
        )
    if result.settings.get("choose_by") == "certified_lower":
        print("chosen by the highest certified lower bound")
    consistent, message = result.ranking()
    print(("ranking: " if consistent else "WARNING: ") + message)


@contextmanager
def _executor(args: argparse.Namespace) -> Iterator[Any]:
    """The Dask executor of ``--scheduler`` / ``--workers`` for the ``with`` block (None: this
    process); a scheduler that cannot be reached fails here, before any long work."""
    from .._util.cluster import dask_executor

    scheduler, workers = getattr(args, "scheduler", None), getattr(args, "workers", None)
    option = "--scheduler" if scheduler is not None else "--workers"
    stack = ExitStack()
    try:
        executor = stack.enter_context(dask_executor(scheduler, workers))
    except ValueError as err:
        field, _, message = str(err).partition(": ")
        raise UserError(f"--{field}: {message}") from None
    except ImportError as err:
        raise UserError(f"{option}: {err}") from None
    with stack:
        yield executor


def _run_pipeline(scene: Scene, args: argparse.Namespace) -> int:
    from ..pipeline.workflow import plan_under_uncertainty

    out = _output_dir(args.out, pipeline=True)
    settings = _pipeline_settings(args)
    with _executor(args) as executor:
        result = plan_under_uncertainty(scene, settings, executor=executor)
    _summary(result)
    _save(_with_command(result, args), out)
    return 0 if result.candidates else 1


def _with_command(result: Any, args: argparse.Namespace) -> Any:
    """``result`` with the command line in its provenance."""
    return dataclasses.replace(result, provenance={**result.provenance, "command": args.command_line})


#: The planner's wall-time budget when neither --budget nor --max-iterations is given, s.
DEFAULT_BUDGET_S = 60.0


def _time_budget(args: argparse.Namespace) -> float | None:
    """The planner's wall-time budget: --budget; without it, none when --max-iterations is given
    (the search then does the same work on any machine), else DEFAULT_BUDGET_S."""
    if args.budget is not None:
        return float(args.budget)
    return None if args.max_iterations is not None else DEFAULT_BUDGET_S


def _shared_switches(args: argparse.Namespace) -> dict[str, Any]:
    """The settings every run command takes from the same switches (the options of
    :class:`~needle_py.pipeline.settings.EvaluationSettings` and both pipelines' settings)."""
    return {
        "noise_model": args.noise_model,
        "mc_runs": args.runs,
        "validate_top": args.top,
        "mc_mode": args.mc_mode,
        "seed": args.seed,
        "progress": not args.quiet,
    }


def _certify_switches(args: argparse.Namespace, base: Any = None) -> dict[str, Any]:
    """``certify``, ``certify_top`` and ``choose_by`` of the needle's settings from --certify,
    --certify-runs, --certify-top and --choose-by; without --certify, ``base``'s certificate (the
    recorded one of --config) or none."""
    from ..certification.certify import CertificationSettings

    recorded = None if base is None else base.certify
    if args.certify is not None and not (math.isfinite(args.certify) and 0 < args.certify < 1):
        raise UserError(f"--certify: the half-width must be in (0, 1), got {args.certify:g}")
    if args.certify is None:
        if args.certify_runs is not None and recorded is None:
            raise UserError("--certify-runs: only with --certify HALF_WIDTH")
        certify = recorded
    else:
        certify = dataclasses.replace(recorded or CertificationSettings(), half_width=args.certify)
        certify = dataclasses.replace(certify, relative_width=None)
    if certify is not None and args.certify_runs is not None:
        certify = dataclasses.replace(certify, max_runs=args.certify_runs)
    return {"certify": certify, "certify_top": args.certify_top, "choose_by": args.choose_by}


def _pipeline_settings(args: argparse.Namespace) -> Any:
    """The :class:`~needle_py.pipeline.settings.PipelineSettings` of the switches; those not given
    (None) keep the settings' defaults."""
    from ..pipeline.settings import PipelineSettings
    from ..planning.planner import PlannerSettings
    from ..refinement.sequential_convex import RefinementSettings

    # With --config, the recorded settings, the switches given replacing theirs (see _config_defaults).
    base: PipelineSettings | None = getattr(args, "config_settings", None)
    budget = _time_budget(args)
    limits = {"n_plans": args.n_plans, "time_budget_s": budget, "max_iterations": args.max_iterations}
    planner = (
        PlannerSettings(**limits)
        if base is None or base.planner is None
        else dataclasses.replace(base.planner, **limits)
    )
    refinement = None
    if args.refine:
        refinement = (
            base.refinement
            if base is not None and base.refinement is not None
            else RefinementSettings(noise_model=args.noise_model)
        )
    given = {"sensor": args.sensor, "solver": args.solver, "aim_inside": args.aim_inside}
    return PipelineSettings(
        n_candidates=args.n_plans,
        time_budget_s=budget,
        rigid_planning=args.rigid,
        planner=planner,
        refinement=refinement,
        **_shared_switches(args),
        **_certify_switches(args, base),
        **{k: v for k, v in given.items() if v is not None},
    )


#: ``demo``'s defaults on a 3-D scene, where its 2-D ones would take long: (option, attribute, value).
DEMO3_DEFAULTS = (("--n-plans", "n_plans", 4), ("--runs", "runs", 300), ("--budget", "budget", 20.0))


def _given(args: argparse.Namespace, option: str) -> bool:
    """Whether ``option`` is on the command line (``--option VALUE`` or ``--option=VALUE``)."""
    return any(w == option or w.startswith(option + "=") for w in args.command_line[2:])


def cmd_demo(args: argparse.Namespace) -> int:
    from ..tissue.scene3 import Scene3

    scene = Scene.default() if args.demo_scene is None else _load_any_scene(args.demo_scene)
    if not isinstance(scene, Scene3):
        if args.deforming:
            raise UserError(_DEFORMING_2D)
        return _run_pipeline(scene, args)
    for option, name, value in DEMO3_DEFAULTS:
        if not _given(args, option) and not (option == "--budget" and args.max_iterations is not None):
            setattr(args, name, value)
    return _run_needle3(scene, args)


#: What --deforming says for a 2-D scene.
_DEFORMING_2D = "--deforming: only for 3-D scenes (a 2-D run is in deforming tissue unless --rigid)"


def _refuse3(args: argparse.Namespace) -> None:
    """The options a 3-D run does not take, each named in a UserError."""
    for option, given in (
        ("--solver", args.solver is not None),
        ("--sensor image", args.sensor == "image"),
    ):
        if given:
            raise UserError(f"{option}: not for 3-D scenes yet (the 3-D method runs on the generic paths)")
    if args.rigid and args.deforming:
        raise UserError("--deforming: give --rigid or --deforming, not both")


def _planner3_settings(args: argparse.Namespace) -> Any:
    """The 3-D RRT's :class:`~needle_py.planning.planner.PlannerSettings` of the switches."""
    from ..planning.planner import PlannerSettings

    return PlannerSettings(
        args.n_plans,
        _time_budget(args),
        max_iterations=args.max_iterations,
        progress=not args.quiet,
        **({} if args.aim_inside is None else {"aim_inside": args.aim_inside}),
    )


def _run_needle3(scene: Any, args: argparse.Namespace) -> int:
    """The method on a 3-D scene (:func:`~needle_py.pipeline.workflow.plan_under_uncertainty3`): in
    rigid kinematic tissue unless --deforming."""
    from ..pipeline.settings import EvaluationSettings
    from ..pipeline.workflow import plan_under_uncertainty3
    from ..refinement.sequential_convex import RefinementSettings

    _refuse3(args)
    out = _output_dir(args.out, pipeline=True)
    if args.deforming:
        log.warning("--deforming: each plan's linearisation in deforming 3-D tissue takes tens of seconds")
    evaluation = EvaluationSettings(sensor=args.sensor, **_shared_switches(args), **_certify_switches(args))
    refinement = RefinementSettings() if args.refine else None
    with _executor(args) as executor:
        result = plan_under_uncertainty3(
            scene,
            _planner3_settings(args),
            evaluation,
            deforming=args.deforming,
            refinement=refinement,
            executor=executor,
        )
    _summary(result)
    _save(_with_command(result, args), out)
    return 0 if result.candidates else 1


def cmd_run(args: argparse.Namespace) -> int:
    config_scene = getattr(args, "config_scene", None)
    if args.scene is None:
        if config_scene is None:
            raise UserError("SCENE: give a scene (a TOML file or a built-in name) or --config RESULT_JSON")
        return _run_pipeline(config_scene, args)
    from ..tissue.scene3 import Scene3

    manipulation = _load_manipulation(args.scene)
    if manipulation is not None:
        if config_scene is not None:
            raise UserError("--config: only for needle scenes, not for the manipulation scenario")
        return _run_manipulation(manipulation, args)
    scene = _load_any_scene(args.scene)
    if isinstance(scene, Scene3):
        if config_scene is not None:
            raise UserError("--config: only for 2-D needle scenes, not for a 3-D one yet")
        return _run_needle3(scene, args)
    if args.deforming:
        raise UserError(_DEFORMING_2D)
    return _run_pipeline(scene, args)


#: ``run``'s switches and the recorded settings (``result.json``'s ``settings``) they set.
_CONFIG_SWITCHES = {
    "n_plans": "n_candidates",
    "budget": "time_budget_s",
    "seed": "seed",
    "runs": "mc_runs",
    "top": "validate_top",
    "noise_model": "noise_model",
    "mc_mode": "mc_mode",
    "sensor": "sensor",
    "solver": "solver",
    "aim_inside": "aim_inside",
    "rigid": "rigid_planning",
    "certify_top": "certify_top",
    "choose_by": "choose_by",
}


def _config_defaults(arg: str) -> dict[str, Any]:
    """``run --config RESULT_JSON``: the defaults of ``run``'s switches from the settings a needle
    run recorded, the complete settings (``config_settings``, for those no switch sets) and the
    scene rebuilt from its definition (``config_scene``); switches given replace them."""
    from ..pipeline.settings import PipelineSettings

    path = Path(arg)
    if not path.is_file():
        raise UserError(f"--config: file not found: {arg}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise UserError(f"--config: cannot read {arg} ({err})") from None
    fmt = data.get("format") if isinstance(data, dict) else None
    if not isinstance(fmt, dict) or fmt.get("name") != "needle_py.result":
        raise UserError(f"--config: {arg} is not a needle_py result.json")
    if data.get("system") != "Simulator":
        raise UserError(f"--config: {arg} is a run of {data.get('system')}, not of a needle scene")
    scene_record = data.get("scene")
    if not isinstance(scene_record, dict) or "definition" not in scene_record:
        raise UserError(
            f"--config: {arg} does not record its scene's definition (written by an older version)"
        )
    try:
        settings = PipelineSettings.from_record(data.get("settings", {}))
        scene = Scene.from_dict(scene_record["definition"], name=str(scene_record.get("name", "scene")))
    except ValueError as err:
        raise UserError(f"--config: {arg}: {err}") from None
    if scene.fingerprint() != scene_record.get("fingerprint"):
        raise UserError(f"--config: {arg}: scene.definition does not match scene.fingerprint")
    assert settings.planner is not None  # resolved by PipelineSettings
    return {
        **{switch: getattr(settings, name) for switch, name in _CONFIG_SWITCHES.items()},
        "max_iterations": settings.planner.max_iterations,
        "refine": settings.refinement is not None,
        "config_settings": settings,
        "config_scene": scene,
    }


#: The built-in name of the planar tissue manipulation scenario (``needle-plan run manipulation``).
MANIPULATION = "manipulation"
#: The manipulation's RRT (:func:`needle_py.planning.planner.plan_system`; n_plans and the time budget come from
#: --n-plans and --budget): short plans (at most 6 stages, each linearised in about 0.7 s), with final
#: lesion positions at least 0.5 mm apart, the settings the README's estimate-against-Monte-Carlo table used.
MANIPULATION_PLANNER_OPTIONS: dict[str, Any] = {
    "max_iterations": 1000,
    "max_stages": 6,
    "n_controls": 4,
    "min_final_distance": 0.5,
}


def _load_manipulation(arg: str) -> Any:
    """The ManipulationScene ``run`` was given, or None for a needle scene: the built-in name
    ``manipulation`` (when no such file exists), or a TOML file whose top-level ``kind`` is
    ``"manipulation"`` (the rest of the file as ``ManipulationScene.write_toml`` writes it). A
    needle scene file has no ``kind`` (or ``kind = "needle"``)."""
    from ..systems.manipulation import ManipulationScene

    path = Path(arg)
    if arg == MANIPULATION and not path.exists():
        return ManipulationScene.default()
    if path.suffix != ".toml" or not path.is_file():
        return None
    try:
        from .._util import toml

        data = toml.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None  # the needle loader reports it
    kind = data.pop("kind", "needle")
    if kind == "needle":
        return None
    if kind != MANIPULATION:
        raise UserError(f'{arg}: kind: expected "manipulation" or "needle" (the default), got {kind!r}')
    try:
        return ManipulationScene.from_dict(data)
    except ValueError as err:
        raise UserError(f"{arg}: {err}") from None


def _run_manipulation(scene: Any, args: argparse.Namespace) -> int:
    """The pipeline on the manipulation scenario (a System, model §12)."""
    from ..pipeline.settings import SystemPipelineSettings
    from ..pipeline.workflow import plan_under_uncertainty
    from ..planning.planner import SystemPlannerSettings
    from ..systems.manipulation import ManipulationSimulator

    aim = "--aim-inside" if args.aim_inside else "--no-aim-inside"
    for option, given in (
        ("--rigid", args.rigid),
        ("--refine", args.refine),
        ("--solver", args.solver is not None),
        (aim, args.aim_inside is not None),
        ("--deforming", args.deforming),
    ):
        if given:
            raise UserError(f"{option}: only for needle scenes, not for the manipulation scenario")
    certify = _certify_switches(args)
    try:
        system = ManipulationSimulator(scene)
    except ImportError as err:
        raise UserError(str(err)) from None
    out = _output_dir(args.out, pipeline=True)
    with _executor(args) as executor:
        options = dict(MANIPULATION_PLANNER_OPTIONS)
        if args.max_iterations is not None:
            options["max_iterations"] = args.max_iterations
        settings = SystemPipelineSettings(
            n_candidates=args.n_plans,
            time_budget_s=_time_budget(args),
            sensor=args.sensor,
            planner=SystemPlannerSettings(**options),
            **_shared_switches(args),
            **certify,
        )
        result = plan_under_uncertainty(system, settings, executor=executor)
    _summary(result)
    _save(_with_command(result, args), out)
    return 0 if result.candidates else 1


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ..pipeline.settings import EvaluationSettings
    from ..pipeline.workflow import evaluate_plans
    from ..planning.planner import load_plans
    from ..tissue.simulator import Simulator

    scene_arg = _scene_argument(args)
    if not Path(args.plans).is_file():
        raise UserError(f"plans file not found: {args.plans}")
    if scene_arg is not None:
        scene = _load_scene(scene_arg)
    else:  # the scene the plans file records
        from ..planning.planner import plans_scene

        try:
            scene = plans_scene(args.plans)
        except ValueError as err:
            raise UserError(f"SCENE: {err}") from None
    out = _output_dir(args.out, pipeline=True)
    sim = Simulator(scene)
    try:
        plans = load_plans(args.plans, sim)
    except (OSError, KeyError) as err:
        raise UserError(f"{args.plans}: cannot read plans ({err})") from None
    with _executor(args) as executor:
        settings = EvaluationSettings(
            sensor=args.sensor, solver=args.solver, **_shared_switches(args), **_certify_switches(args)
        )
        result = evaluate_plans(sim, plans, settings, executor=executor)
    _summary(result)
    _save(_with_command(result, args), out)
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from .experiments import EXPERIMENTS, run_experiment

    if args.name not in EXPERIMENTS:
        raise UserError(
            f"unknown experiment {args.name!r}{did_you_mean(args.name, EXPERIMENTS)}; "
            f"choose from {', '.join(EXPERIMENTS)}"
        )
    scene_arg = _scene_argument(args)
    scene = _load_scene(scene_arg) if scene_arg else None
    out = _output_dir(args.out or f"out/experiment-{args.name}")
    options = {
        k: v
        for k, v in (
            ("n_plans", args.n_plans),
            ("runs", args.runs),
            ("budget", args.budget),
            ("max_iterations", args.max_iterations),
            ("loops", args.loops),
            ("sensors", args.sensors),
            ("data", args.data),
        )
        if v is not None
    }
    try:
        with _executor(args) as executor:
            report = run_experiment(
                args.name,
                out,
                seed=args.seed,
                progress=not args.quiet,
                scene=scene,
                executor=executor,
                **options,
            )
    except OSError as err:
        raise UserError(f"cannot write into {out}: {err.strerror or err}") from None
    print(f"report: {report}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..output.plots import save_simulation_figure
    from ..tissue.scene3 import Scene3
    from ..tissue.simulator import Simulator

    scene = _load_any_scene(args.scene)
    if isinstance(scene, Scene3):
        return _simulate3(scene, args)
    controls = _load_controls(args.controls) if args.controls else straight_insertion(scene)
    out = _output_dir(args.out)
    sim = Simulator(scene, rigid=args.rigid)
    states = sim.rollout(sim.initial_state(), controls)
    final = states[-1]
    moved = sim.target_displacement(final)
    tip = final.tip_pose
    log.info(
        "scene %r: %d nodes, %d stages, inserted %.1f mm%s",
        scene.name,
        len(sim.nodes),
        len(controls),
        final.inserted_length,
        " (rigid tissue)" if sim.rigid else "",
    )
    log.info("target moved %.2f mm in the world", moved)
    log.info(
        "tip: world (%.2f, %.2f) heading %.1f deg; tissue frame (%.2f, %.2f)",
        tip[0],
        tip[1],
        math.degrees(tip[2]),
        final.tip_material[0],
        final.tip_material[1],
    )
    flags = [name for name in ("collided", "exited", "reached") if getattr(final, name)]
    if final.collided:
        assert final.collision_obstacle is not None  # the core sets it with collided
        obstacle = scene.obstacles[final.collision_obstacle].name
        flags[flags.index("collided")] = f"collided with {obstacle!r} in stage {final.collision_stage}"
    clamped = sum(s.clamped for s in states[1:])
    print(
        f"outcome: {'SUCCESS' if final.success else 'FAILURE'}: "
        + (", ".join(flags) if flags else "no collision, target not reached")
        + (f"; {clamped} controls clamped to their bounds" if clamped else "")
    )
    hit = states[final.collision_stage].tip_pose[:2] if final.collision_stage is not None else None
    figure = save_simulation_figure(out / "simulation.png", sim, final, collision=hit)
    print(f"figure: {figure}")
    return 0


def _simulate3(scene: Any, args: argparse.Namespace) -> int:
    """``simulate`` on a 3-D scene: the rollout, its outcome, a VTK time series and a figure."""
    from ..output.plots import save_simulation3_figure
    from ..output.vtk import write_vtk_series
    from ..tissue.simulator import Simulator3

    sim = Simulator3(scene, rigid=args.rigid)
    if args.controls:
        controls = _load_controls(args.controls, width=3)
    else:
        depth = float(np.dot(sim.target_center - sim.entry, sim.frame[:, 2])) + sim.target_radius
        controls = np.tile([2.0, 0.0, 0.0], (max(1, math.ceil(depth / 2.0)), 1))
    out = _output_dir(args.out)
    states = sim.rollout(sim.initial_state(), controls)
    final = states[-1]
    log.info(
        "scene %r: %d nodes, %d tetrahedra, %d stages, inserted %.1f mm%s",
        scene.name,
        len(sim.nodes),
        len(sim.tetrahedra),
        len(controls),
        final.inserted_length,
        " (rigid tissue)" if sim.rigid else "",
    )
    tip = final.tip_world
    log.info("tip: world (%.2f, %.2f, %.2f) mm (RAS)", *tip)
    flags = [name for name in ("collided", "exited", "reached") if getattr(final, name)]
    if final.collided:
        assert final.collision_obstacle is not None
        flags[flags.index("collided")] = (
            f"collided with obstacle {final.collision_obstacle} in stage {final.collision_stage}"
        )
    print(
        f"outcome: {'SUCCESS' if final.success else 'FAILURE'}: "
        + (", ".join(flags) if flags else "no collision, target not reached")
    )
    series = write_vtk_series(sim, states, out / "vtk")
    print(f"vtk: {series}")
    figure = save_simulation3_figure(out / "simulation.png", sim, states)
    print(f"figure: {figure}")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from ..planning.planner import PlannerSettings, plan_candidates, save_plans
    from ..tissue.scene3 import Scene3

    scene = _load_any_scene(args.scene)
    out = _output_file(args.output, ".npz", "--output")
    if isinstance(scene, Scene3):
        return _plan3(scene, args, out)
    if args.coarsening != 1:
        raise UserError("--coarsening: only for 3-D scenes (a 2-D tissue is a triangulation, not cubes)")
    aim = {} if args.aim_inside is None else {"aim_inside": args.aim_inside}
    settings = PlannerSettings(
        args.n_plans, _time_budget(args), max_iterations=args.max_iterations, progress=not args.quiet, **aim
    )
    result = plan_candidates(scene, settings, seed=args.seed, rigid=args.rigid)
    print(
        f"{result.message} in {result.time_used:.1f} s ({result.iterations} expansions, {result.tree_size} nodes "
        f"in {result.trees} trees{'; rigid tissue' if args.rigid else ''})"
    )
    if result.time_to_first is not None:
        log.info("first plan after %.2f s", result.time_to_first)
    for i, p in enumerate(result.plans):
        log.info(
            "  plan %d: %d stages, %.1f mm, ends at (%.2f, %.2f)",
            i,
            p.n_stages,
            p.length,
            p.path[-1, 0],
            p.path[-1, 1],
        )
    if result.plans:
        try:
            save_plans(out, result.plans, scene)
        except OSError as err:
            raise UserError(f"--output: cannot write {args.output}: {err.strerror or err}") from None
        print(f"plans: {out}")
    return 0 if result.plans else 1


def _plan3(scene: Any, args: argparse.Namespace, out: Path) -> int:
    """``plan`` on a 3-D scene: the plans file, the tip paths as VTK and each plan as a 3D Slicer
    markups curve (RAS mm, the material frame: the images' coordinates) beside it."""
    from ..output.plots import save_plans3_figure
    from ..output.vtk import write_markups_curve, write_plans_vtk
    from ..planning.planner3 import Plan3, plan_candidates3, save_plans3
    from ..tissue.simulator import Simulator3

    settings = dataclasses.replace(_planner3_settings(args), coarsening=args.coarsening)
    sim = Simulator3(scene, rigid=args.rigid)
    result = plan_candidates3(scene, settings, seed=args.seed, simulator=sim, rigid=args.rigid)
    plans = cast(list[Plan3], result.plans)
    print(
        f"{result.message} in {result.time_used:.1f} s ({result.iterations} expansions, {result.steps} steps, "
        f"{result.tree_size} nodes in {result.trees} trees{'; rigid tissue' if args.rigid else ''})"
    )
    if result.time_to_first is not None:
        log.info("first plan after %.2f s", result.time_to_first)
    for i, p in enumerate(plans):
        log.info(
            "  plan %d: %d stages, %.1f mm, ends at (%.2f, %.2f, %.2f)", i, p.n_stages, p.length, *p.path[-1]
        )
    if not plans:
        return 1
    try:
        save_plans3(out, plans, scene)
        vtk = write_plans_vtk(out.with_suffix(".vtu"), [p.path for p in plans])
        curves = [
            write_markups_curve(out.with_name(f"{out.stem}_plan{i}.mrk.json"), p.path, f"plan{i}")
            for i, p in enumerate(plans)
        ]
        figure = save_plans3_figure(out.with_suffix(".png"), sim, [p.path for p in plans])
    except OSError as err:
        raise UserError(f"--output: cannot write beside {args.output}: {err.strerror or err}") from None
    print(
        f"plans: {out}\nvtk: {vtk}\nSlicer curves: {curves[0]}"
        + (f" … ({len(curves)})" if len(curves) > 1 else "")
        + f"\nfigure: {figure}"
    )
    return 0


#: Heads a scene file `scene from-medrad` writes.
_MEDRAD_DEFAULTS = (
    "Tissue, obstacles, target and start pose from a Med-RAD case (its masks referenced by path, not\n"
    "copied); the elasticity, the needle's properties and the uncertainty are the built-in block3d\n"
    "scene's: edit them for your tissue."
)

#: Fields of Scene3.from_medrad's messages and the options that give them.
_MEDRAD_FIELDS = {
    "case_dir": "CASE_DIR",
    "target": "--target",
    "start": "--start",
    "region.radius": "--target-radius",
    "tissue.element_size": "--element-size",
    "tissue.region_of_interest": "--margin",
}


def cmd_scene_from_medrad(args: argparse.Namespace) -> int:
    from ..tissue.scene3 import Scene3

    out = _output_file(args.output, ".toml", "--output")
    target: Any = (
        _numbers(args.target, "--target", 3) if "," in args.target else _label_option(args.target, "--target")
    )
    try:
        scene = Scene3.from_medrad(
            args.case_dir,
            target=target,
            start=args.start,
            target_radius=args.target_radius,
            element_size=args.element_size,
            region_of_interest=args.margin if args.margin > 0 else None,
            name=args.name,
        )
    except ValueError as err:
        message = str(err)
        field = next(
            (f for f in sorted(_MEDRAD_FIELDS, key=len, reverse=True) if message.startswith(f)), None
        )
        raise UserError(_MEDRAD_FIELDS[field] + message[len(field) :] if field else message) from None
    try:
        scene.to_toml(out, _MEDRAD_DEFAULTS)
    except OSError as err:
        raise UserError(f"--output: cannot write {args.output}: {err.strerror or err}") from None
    n = scene.needle
    log.info(
        "scene %r: tissue %s, %d obstacle%s (%s), entry %s mm, insertion direction %s",
        scene.name,
        ", ".join(Path(m).name for m in scene.tissue.masks or ()),
        len(scene.obstacles),
        "" if len(scene.obstacles) == 1 else "s",
        ", ".join(o.name for o in scene.obstacles) or "none",
        np.round(n.start, 2).tolist(),
        np.round(n.frame[:, 2], 4).tolist(),
    )
    print(f"scene: {out}")
    return 0


#: Heads a scene file `scene from-labels` writes: what it did not take from the image.
_DEFAULTS_COPIED = (
    "Outlines, entry and heading from the label image; the tissue's elasticity, element size,\n"
    "the needle's properties and the uncertainty are the default scene's: edit them for your tissue."
)

#: Fields of the anatomy functions' messages and the options that give them.
_LABEL_FIELDS = {
    "tissue": "--tissue",
    "target": "--target",
    "obstacles": "--obstacle",
    "entry": "--entry",
    "heading": "--heading",
    "slice": "--slice",
    "tolerance": "--tolerance",
    "min_area": "--min-area",
    "spacing": "--spacing",
    "origin": "--origin",
    "fixed_band": "--fixed-band",
    "element_size": "--element-size",
}


def _numbers(text: str, option: str, count: int) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        want = "a number" if count == 1 else ",".join("XY"[:count])
        raise UserError(f"{option}: expected {want} (mm), got {text!r}")
    return values


def _label_option(text: str, option: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise UserError(f"{option}: expected an integer label, got {text!r}") from None


def _obstacle_labels(items: list[str]) -> dict[int, str]:
    """``--obstacle LABEL=NAME`` switches as {label: name}."""
    obstacles: dict[int, str] = {}
    for item in items:
        label, sep, obstacle_name = item.partition("=")
        if not sep or not obstacle_name:
            raise UserError(f"--obstacle: expected LABEL=NAME, got {item!r}")
        key = _label_option(label, "--obstacle")
        if key in obstacles:
            raise UserError(f"--obstacle: label {key} given twice")
        obstacles[key] = obstacle_name
    return obstacles


def _nifti_labels(source: Path, args: argparse.Namespace) -> tuple[Any, Any, Any, tuple[str, str]]:
    """The labels, spacing, origin and world (RAS+) axes of ``--slice AXIS:INDEX`` of a NIfTI volume."""
    from ..tissue.anatomy import load_label_slice

    if args.slice is None:
        raise UserError("--slice: required for a NIfTI volume (AXIS:INDEX, e.g. k:12)")
    if args.spacing is not None or args.origin is not None:
        raise UserError("--spacing: a NIfTI volume has its own spacing and origin")
    axis, sep, index = args.slice.partition(":")
    if not sep:
        raise UserError(f"--slice: expected AXIS:INDEX (e.g. k:12), got {args.slice!r}")
    image = load_label_slice(source, axis, _label_option(index, "--slice"))
    return image.labels, image.spacing, image.origin, image.axes


def _npy_labels(source: Path, args: argparse.Namespace) -> tuple[Any, Any, Any, None]:
    """The labels of a 2-D ``.npy`` label image, with ``--spacing`` and ``--origin`` (and no world axes)."""
    if args.slice is not None:
        raise UserError("--slice: a .npy file is one 2-D label image")
    if args.spacing is None:
        raise UserError("--spacing: required for a .npy label image (SX,SY mm)")
    from ..tissue.anatomy import MAX_LABEL_PIXELS

    try:
        labels = np.load(source, mmap_mode="r", allow_pickle=False)  # the shape first, from the header
        if labels.size > MAX_LABEL_PIXELS:
            raise UserError(
                f"FILE: {args.file} has {labels.size:,} pixels, above the limit of {MAX_LABEL_PIXELS:,} (MAX_LABEL_PIXELS)"
            )
        labels = np.array(labels)
    except UserError:
        raise
    except Exception as err:
        raise UserError(f"FILE: cannot read {args.file} ({err})") from None
    spacing = (
        _numbers(args.spacing, "--spacing", 2)
        if "," in args.spacing
        else _numbers(args.spacing, "--spacing", 1) * 2
    )
    origin = _numbers(args.origin, "--origin", 2) if args.origin is not None else (0.0, 0.0)
    return labels, spacing, origin, None


def cmd_scene_from_labels(args: argparse.Namespace) -> int:
    from ..output.plots import save_labels_figure

    source = Path(args.file)
    name = source.name.lower()
    kind = "nifti" if name.endswith((".nii", ".nii.gz")) else "npy" if name.endswith(".npy") else None
    if kind is None:
        raise UserError(f"FILE: expected a .nii, .nii.gz or .npy label image, got {args.file}")
    if not source.is_file():
        raise UserError(f"FILE: not found: {args.file}")
    out = _output_file(args.output, ".toml", "--output")
    figure = out.with_suffix(".png")
    obstacles = _obstacle_labels(args.obstacle)
    entry = _numbers(args.entry, "--entry", 2)
    options = {} if args.element_size is None else {"element_size": args.element_size}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = _nifti_labels if kind == "nifti" else _npy_labels
            labels, spacing, origin, axes = reader(source, args)
            scene = Scene.from_labels(
                labels,
                spacing,
                origin,
                tissue=_label_option(args.tissue, "--tissue"),
                obstacles=obstacles,
                target=_label_option(args.target, "--target"),
                entry=entry,
                heading=args.heading if args.heading_deg is None else math.radians(args.heading_deg),
                tolerance=args.tolerance,
                min_area=args.min_area,
                name=args.name or out.stem,
                **options,
            )
    except ValueError as err:
        message = str(err)
        field = message.split(":", 1)[0].split("[", 1)[0].split(".", 1)[0]
        raise UserError(
            _LABEL_FIELDS[field] + message[len(field) :] if field in _LABEL_FIELDS else message
        ) from None
    for w in caught:
        log.warning("%s", w.message)
    try:
        save_labels_figure(figure, labels, spacing, origin, scene, axes=axes)
        scene.to_toml(out, _DEFAULTS_COPIED)
    except OSError as err:
        raise UserError(f"--output: cannot write {args.output}: {err.strerror or err}") from None
    t = scene.tissue
    assert scene.target.polygon is not None  # Scene.from_labels builds a polygon target
    log.info(
        "scene %r: tissue %d vertices (fixed edges %s), %d obstacle%s (%s), target %d vertices",
        scene.name,
        len(t.polygon),
        ", ".join(map(str, t.fixed_edges)),
        len(scene.obstacles),
        "" if len(scene.obstacles) == 1 else "s",
        ", ".join(o.name for o in scene.obstacles) or "none",
        len(scene.target.polygon),
    )
    n = scene.needle
    log.info(
        "entry (%.2f, %.2f) mm, heading %.6g rad (%.4g deg)",
        n.entry[0],
        n.entry[1],
        n.heading,
        math.degrees(n.heading),
    )
    log.info(
        "tissue and needle properties are the default scene's (Young's modulus %g MPa, curvature radius "
        "%.4g mm, ...): edit %s for your tissue",
        scene.tissue.youngs_modulus,
        1 / n.max_curvature,
        out.name,
    )
    print(f"scene: {out}")
    print(f"figure: {figure}")
    return 0


def _pipeline_options(p: argparse.ArgumentParser, runs: int = 2000, top: int | None = 3) -> None:
    p.add_argument(
        "--runs",
        type=int,
        default=runs,
        help=f"Monte-Carlo runs per validated plan (default {runs}; 0: none)",
    )
    p.add_argument(
        "--top",
        type=int,
        default=top,
        help="validate the N best-estimated plans" + (f" (default {top})" if top else " (default all)"),
    )
    p.add_argument(
        "--noise-model",
        choices=("persistent", "per_stage"),
        default="persistent",
        help="model of the controller and the estimate (default persistent)",
    )
    p.add_argument(
        "--mc-mode",
        choices=("persistent", "per_stage"),
        default="persistent",
        help="how Monte Carlo draws the tissue parameters (default persistent)",
    )
    p.add_argument(
        "--sensor",
        choices=("tissue", "world", "image"),
        default=None,
        help="imaging model: world (the default for needle scenes) or tissue; image for the "
        "manipulation scenario (its default)",
    )
    p.add_argument(
        "--solver",
        choices=("condensed", "full"),
        default=None,
        help="Monte-Carlo tissue solve: condensed on a band around the plan (default) or full (needle only)",
    )


#: ``demo``'s certificate of the chosen plan when --certify is not given: ±2 points at 95%.
DEMO_CERTIFY = 0.02


def _certify_options(p: argparse.ArgumentParser, default: float | None = None) -> None:
    from ..certification.certify import CertificationSettings
    from ..pipeline.settings import CHOICE_RULES

    p.add_argument(
        "--certify",
        type=float,
        default=default,
        metavar="HALF_WIDTH",
        help="certify the best-estimated candidates' success probability to a 95%% interval of this "
        "half-width (0.01: ±1 point) by simulator runs on chosen draws"
        + (f" (default {default:g}; --no-certify: none)" if default is not None else ""),
    )
    if default is not None:
        p.add_argument(
            "--no-certify", dest="certify", action="store_const", const=None, help="no certificate"
        )
    p.add_argument(
        "--certify-runs",
        type=int,
        default=None,
        metavar="MAX",
        help=f"simulator runs a certificate may use at most (default {CertificationSettings.max_runs})",
    )
    p.add_argument(
        "--certify-top",
        type=int,
        default=1,
        metavar="N",
        help="certify the N best-estimated candidates (default 1: the chosen plan)",
    )
    p.add_argument(
        "--choose-by",
        choices=CHOICE_RULES,
        default=CHOICE_RULES[0],
        metavar="RULE",
        help="choose the plan by its estimate (default) or, among the certified, by the certified "
        "lower bound: certified_lower (needs --certify and --certify-top >= 2)",
    )


def _names(
    option: str, text: str, experiment: str, choices: tuple[str, ...], takers: tuple[str, ...]
) -> list[str]:
    """An experiment's list switch (``--loops``, ``--sensors``): comma-separated, distinct names of
    ``choices``, for an experiment of ``takers``."""
    from .experiments import EXPERIMENTS

    if experiment in EXPERIMENTS and experiment not in takers:  # an unknown one is named later
        raise UserError(
            f"{option}: only for the {' and '.join(takers)} experiment{'s' * (len(takers) > 1)}, "
            f"not {experiment!r}"
        )
    names = [x.strip() for x in text.split(",")]
    for x in names:
        if x not in choices:
            raise UserError(
                f"{option}: expected {' and/or '.join(choices)}, comma-separated, got {x!r} in {text!r}"
            )
    if len(set(names)) != len(names):
        raise UserError(f"{option}: a {option[2:-1]} is named twice in {text!r}")
    return names


def _cluster_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run the Monte Carlos on a Dask scheduler, e.g. tcp://host:8786 (the distributed extra)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="run the Monte Carlos on a local Dask cluster of N worker processes",
    )


def _budget_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help=f"planner wall-time budget, s (default {DEFAULT_BUDGET_S:g}; none with --max-iterations alone)",
    )
    p.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        metavar="N",
        help="planner expansions at most; without --budget the search has no wall-time limit, so the "
        "same seed gives the same plans on any machine",
    )


def _planning_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n-plans", type=int, default=20, help="candidate plans wanted (default 20)")
    _budget_options(p)
    p.add_argument(
        "--rigid",
        action="store_true",
        help="plan and estimate ignoring deformation (the baseline); a 3-D scene is run in rigid "
        "kinematic tissue anyway unless --deforming",
    )
    p.add_argument(
        "--deforming",
        action="store_true",
        help="3-D scenes: estimate and validate in the deforming tissue (the plans are made in rigid "
        "tissue); its linearisation takes tens of seconds a plan, its Monte Carlo runs in the core",
    )
    p.add_argument(
        "--refine", action="store_true", help="refine every candidate by chance-constrained SCP (clarabel)"
    )
    _aim_option(p)


def _aim_option(p: argparse.ArgumentParser) -> None:
    # None when not given, so that a command without aiming (the manipulation) can refuse it.
    p.add_argument(
        "--aim-inside",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="deepen the plans found into the target instead of stopping at its rim "
        "(PlannerSettings.aim_inside; default on, needle scenes only)",
    )


def _verbosity_options(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="only errors and the result lines: no progress messages, warnings or bars",
    )
    group.add_argument(
        "-v", "--verbose", action="store_true", help="debug messages too (on stderr, with their logger)"
    )


#: The top-level help's account of the conventions every command follows.
CONVENTIONS = """\
conventions:
  SCENE      a positional argument of every command that takes a scene (run SCENE, plan [SCENE],
             simulate [SCENE], evaluate PLANS [SCENE], experiment NAME [SCENE]): a TOML file or
             a built-in name; evaluate defaults to the scene its plans file records
  -o/--output FILE   the one file a command writes (plan, scene from-labels)
  --out DIR          the directory of a command that writes several (demo, run, evaluate,
                     experiment, simulate)
  --seed N --max-iterations N   reproducible plans: an iteration budget without --budget
                     does the same work on any machine
  run --config DIR/result.json  repeats a run (switches given replace the recorded ones)
  output     the result lines on stdout; progress messages on stdout, warnings and errors on
             stderr; -q/--quiet keeps only errors and the result lines, -v/--verbose adds
             debug messages
"""


def build_parser(run_defaults: dict[str, Any] | None = None) -> argparse.ArgumentParser:
    """The command line's parser; ``run_defaults`` replace ``run``'s defaults (``--config``)."""
    from .._util.provenance import VERSION

    common = _Parser(add_help=False)
    common.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    common.add_argument("--jobs", type=int, default=None, help="worker threads (default: all cores)")
    _verbosity_options(common)
    parser = _Parser(
        prog="needle-plan",
        description=__doc__,
        epilog=CONVENTIONS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {VERSION}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    demo = sub.add_parser(
        "demo",
        parents=[common],
        help="the whole pipeline on the default scene (a few minutes) or on a built-in 3-D scene",
    )
    demo.add_argument(
        "--scene",
        dest="demo_scene",
        default=None,
        metavar="SCENE",
        help="a scene instead of the default one; on a 3-D scene (e.g. block3d) the defaults are "
        + ", ".join(f"{o} {v:g}" for o, _, v in DEMO3_DEFAULTS)
        + " and the certificate ±2 points (about 9 s on 2 cores)",
    )
    _planning_options(demo)
    _pipeline_options(demo)
    _certify_options(demo, DEMO_CERTIFY)
    _cluster_options(demo)
    demo.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    demo.set_defaults(func=cmd_demo)

    run = sub.add_parser("run", parents=[common], help="the whole pipeline on a scene")
    run.add_argument(
        "scene",
        nargs="?",
        help="scene TOML file or built-in scene name; 'manipulation' (the planar tissue "
        "manipulation scenario, the manipulation extra) or a TOML file "
        'with kind = "manipulation" (default with --config: the recorded scene)',
    )
    run.add_argument(
        "--config",
        metavar="RESULT_JSON",
        default=None,
        help="repeat a needle run: its result.json's scene and complete settings (the switches "
        "given replace the recorded ones)",
    )
    _planning_options(run)
    _pipeline_options(run)
    _certify_options(run)
    _cluster_options(run)
    run.add_argument("--out", default="out/run", help="output directory (default out/run)")
    run.set_defaults(func=cmd_run, **(run_defaults or {}))

    plan = sub.add_parser(
        "plan", parents=[common], help="plan candidate insertions with the RRT through the deforming tissue"
    )
    plan.add_argument(
        "scene", nargs="?", help="scene TOML file or built-in scene name (default: the default scene)"
    )
    plan.add_argument(
        "-o", "--output", default="plans.npz", help="plans file to write (.npz; default plans.npz)"
    )
    plan.add_argument("--n-plans", type=int, default=20, help="distinct plans wanted (default 20)")
    _budget_options(plan)
    plan.add_argument("--rigid", action="store_true", help="plan ignoring deformation (the baseline)")
    plan.add_argument(
        "--coarsening",
        type=int,
        default=1,
        metavar="K",
        help="3-D deforming tissue in cubes: search in cubes K times larger, each plan replayed and "
        "checked in the scene's own tissue (PlannerSettings.coarsening; default 1; 3 on a Med-RAD liver: "
        "first plan in seconds, not minutes)",
    )
    _aim_option(plan)
    plan.set_defaults(func=cmd_plan)

    ev = sub.add_parser("evaluate", parents=[common], help="estimate and validate the plans of a plans file")
    ev.add_argument("plans", help="plans file (.npz, from `needle-plan plan` or `run`)")
    ev.add_argument(
        "scene",
        nargs="?",
        help="scene TOML file or built-in name the plans were made for (default: the one the plans "
        "file records)",
    )
    ev.add_argument("--scene", dest="scene_option", help=argparse.SUPPRESS)  # before the positional
    _pipeline_options(ev, top=None)
    _certify_options(ev)
    _cluster_options(ev)
    ev.add_argument("--out", default="out/evaluate", help="output directory (default out/evaluate)")
    ev.set_defaults(func=cmd_evaluate)

    ex = sub.add_parser(
        "experiment", parents=[common], help="one of the paper's experiments, with its own report"
    )
    ex.add_argument(
        "name",
        help="accuracy, deformation, selection, noise-model, softness, sensor, refinement, suite or medrad",
    )
    ex.add_argument("scene", nargs="?", help="scene TOML file or built-in name (default: the default scene)")
    ex.add_argument("--scene", dest="scene_option", help=argparse.SUPPRESS)  # before the positional
    ex.add_argument("--n-plans", type=int, default=None, help="candidate plans (default: the experiment's)")
    ex.add_argument(
        "--runs", type=int, default=None, help="Monte-Carlo runs per plan (default: the experiment's)"
    )
    ex.add_argument(
        "--budget",
        type=float,
        default=None,
        help="planner wall-time budget per run, s (default: the experiment's; none with --max-iterations alone)",
    )
    ex.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        metavar="N",
        help="planner expansions per run at most; without --budget no wall-time limit (reproducible plans)",
    )
    ex.add_argument(
        "--loops",
        default=None,
        metavar="LOOP[,LOOP]",
        help="deformation and suite only: closed (LQG feedback) and/or open (the nominal controls "
        "alone, plans chosen by the open-loop estimate), comma-separated (default closed,open)",
    )
    ex.add_argument(
        "--sensors",
        default=None,
        metavar="SENSOR[,SENSOR]",
        help="accuracy and medrad only: the controllers' imaging, tissue and/or world, comma-separated, one "
        "table each (default: accuracy tissue, the paper's tables; medrad both; the run commands' --sensor "
        "defaults to world)",
    )
    ex.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="medrad only: a Med-RAD directory (Data/ of a checkout, or any folder of case folders)",
    )
    ex.add_argument("--out", default=None, help="output directory (default out/experiment-NAME)")
    _cluster_options(ex)
    ex.set_defaults(func=cmd_experiment)

    sim = sub.add_parser(
        "simulate",
        parents=[common],
        help="run a straight insertion (or given controls) and draw the deformed tissue",
    )
    sim.add_argument(
        "scene", nargs="?", help="scene TOML file or built-in scene name (default: the default scene)"
    )
    sim.add_argument(
        "--controls",
        help="controls file: T rows of (insertion mm, curvature command in [-1, 1]); .npy, .csv or whitespace text",
    )
    sim.add_argument("--rigid", action="store_true", help="switch tissue deformation off")
    sim.add_argument("--out", default="out/simulate", help="output directory (default: out/simulate)")
    sim.set_defaults(func=cmd_simulate)

    scene_cmd = sub.add_parser("scene", help="make scenes")
    scene_sub = scene_cmd.add_subparsers(dest="scene_command", required=True, parser_class=_Parser)
    fl = scene_sub.add_parser(
        "from-labels", help="a scene from a segmentation: a NIfTI label volume's slice or a .npy label image"
    )
    fl.add_argument(
        "file", help="label image: .nii / .nii.gz (with --slice) or .npy, a 2-D array (with --spacing)"
    )
    fl.add_argument(
        "--slice", help="AXIS:INDEX, the voxel axis (i, j, k or 0, 1, 2) and index of the NIfTI slice"
    )
    fl.add_argument("--spacing", help="pixel size of a .npy image, mm: S or SX,SY (axis 0 is x)")
    fl.add_argument("--origin", help="centre of pixel [0, 0] of a .npy image, mm: X,Y (default 0,0)")
    fl.add_argument("--tissue", required=True, help="label of the tissue")
    fl.add_argument(
        "--obstacle",
        action="append",
        default=[],
        metavar="L=NAME",
        help="an obstacle label and its name (repeat)",
    )
    fl.add_argument("--target", required=True, help="label of the target (one region)")
    fl.add_argument("--entry", required=True, help="entry point X,Y, mm (moved onto the tissue outline)")
    heading = fl.add_mutually_exclusive_group(required=True)
    heading.add_argument("--heading", type=float, help="initial heading, rad from +x counter-clockwise")
    heading.add_argument("--heading-deg", type=float, help="the initial heading in degrees instead")
    fl.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="outline simplification tolerance, mm (default a quarter pixel)",
    )
    fl.add_argument(
        "--min-area",
        type=float,
        default=None,
        help="regions smaller than this are dropped, mm² (default 4 pixels)",
    )
    fl.add_argument(
        "--element-size", type=float, default=None, help="mesh edge length, mm (default the default scene's)"
    )
    fl.add_argument("--name", default=None, help="scene name (default: the output file's stem)")
    fl.add_argument(
        "-o",
        "--output",
        default="scene.toml",
        help="scene file to write (.toml; the figure goes beside it as .png)",
    )
    _verbosity_options(fl)
    fl.set_defaults(func=cmd_scene_from_labels, seed=None, jobs=None)

    fm = scene_sub.add_parser(
        "from-medrad", help="a 3-D scene from a Med-RAD case directory (masks referenced, not copied)"
    )
    fm.add_argument(
        "case_dir", metavar="CASE_DIR", help="a Med-RAD case folder (masks, target*.txt, *start*.txt)"
    )
    fm.add_argument(
        "--target",
        default="0",
        help="index of the case's target (sorted by number) or a RAS point X,Y,Z mm (default 0)",
    )
    fm.add_argument("--start", type=int, default=0, help="index of the start pose (default 0)")
    fm.add_argument(
        "--target-radius", type=float, default=5.0, help="radius of the target sphere, mm (default 5)"
    )
    fm.add_argument("--element-size", type=float, default=4.0, help="tissue cube edge, mm (default 4)")
    fm.add_argument(
        "--margin",
        type=float,
        default=30.0,
        help="region of interest: the corridor's box grown by this, mm (default 30; 0 or less: the whole organ)",
    )
    fm.add_argument("--name", default=None, help="scene name (default: from the case's folders)")
    fm.add_argument("-o", "--output", default="scene.toml", help="scene file to write (.toml)")
    _verbosity_options(fm)
    fm.set_defaults(func=cmd_scene_from_medrad, seed=None, jobs=None)
    return parser


#: Most local Dask workers (--workers): one process each.
_MAX_WORKERS = 256
#: (option, attribute, smallest value) of the count options; an absent or None option is not checked.
_COUNTS = (
    ("--seed", "seed", 0),
    ("--n-plans", "n_plans", 1),
    ("--runs", "runs", 0),
    ("--top", "top", 1),
    ("--max-iterations", "max_iterations", 1),
    ("--certify-runs", "certify_runs", 2),
    ("--certify-top", "certify_top", 1),
)


def _check_options(args: argparse.Namespace) -> None:
    """Every count and budget option of the command in range, before anything runs; the message
    names the option."""
    for option, name, low in _COUNTS:
        value = getattr(args, name, None)
        if value is not None and value < low:
            raise UserError(f"{option}: must be >= {low}, got {value}")
    from .._util.arrays import MAX_SEED
    from ..validation.montecarlo import MAX_RUNS

    if args.seed is not None and args.seed > MAX_SEED:
        raise UserError(f"--seed: must be < 2**64, got {args.seed}")
    if getattr(args, "runs", None) is not None and args.runs > MAX_RUNS:
        raise UserError(f"--runs: must be <= {MAX_RUNS:,} (Monte-Carlo runs per plan), got {args.runs}")
    if getattr(args, "loops", None) is not None:
        from .experiments import LOOP_EXPERIMENTS

        args.loops = _names("--loops", args.loops, args.name, LOOPS, LOOP_EXPERIMENTS)
    if getattr(args, "sensors", None) is not None:
        from .experiments import SENSOR_EXPERIMENTS

        args.sensors = _names("--sensors", args.sensors, args.name, SENSORS, SENSOR_EXPERIMENTS)
    budget = getattr(args, "budget", None)
    if budget is not None and not (math.isfinite(budget) and budget > 0):
        raise UserError(f"--budget: must be a positive number of seconds, got {budget:g}")
    if args.jobs is not None and not 1 <= args.jobs <= _core.MAX_THREADS:
        raise UserError(f"--jobs: must be in [1, {_core.MAX_THREADS}], got {args.jobs}")
    scheduler, workers = getattr(args, "scheduler", None), getattr(args, "workers", None)
    if scheduler is not None and workers is not None:
        raise UserError("--scheduler: give --scheduler or --workers, not both")
    if workers is not None and not 1 <= workers <= _MAX_WORKERS:
        raise UserError(f"--workers: must be in [1, {_MAX_WORKERS}], got {workers}")
    if scheduler is not None:
        from .._util.cluster import check_address

        try:
            check_address(scheduler)
        except ValueError as err:
            raise UserError(f"--{err}") from None


class _Console(logging.StreamHandler):  # type: ignore[type-arg]
    """A handler writing to ``sys.stdout`` or ``sys.stderr`` as it is when a record comes (a
    redirection or a test's capture made after the handler)."""

    def __init__(self, stream_name: str, levels: Any, formatter: logging.Formatter) -> None:
        super().__init__()
        self._stream_name = stream_name
        self.addFilter(lambda record: levels(record.levelno))
        self.setFormatter(formatter)

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = getattr(sys, self._stream_name)
        super().emit(record)


class _Prefixed(logging.Formatter):
    """``needle-plan: warning: message``; a debug record names its logger too."""

    def format(self, record: logging.LogRecord) -> str:
        who = f"{record.name}: " if record.levelno < logging.INFO else ""
        return f"needle-plan: {record.levelname.lower()}: {who}{record.getMessage()}"


def _log_warning(message: Any, category: Any, filename: str, lineno: int, *_: Any, **__: Any) -> None:
    """``warnings.showwarning`` under the command: a warning is a log record (``--quiet`` hides it)."""
    log.warning("%s", message)


@contextmanager
def console_logging(quiet: bool = False, verbose: bool = False) -> Iterator[None]:
    """Show the package's log records for the ``with`` block: INFO on stdout as plain lines, the other
    levels on stderr prefixed ``needle-plan: LEVEL:``; warnings (:mod:`warnings`) logged too. The
    level is INFO, ERROR with ``quiet``, DEBUG with ``verbose``. The package logger is as it was
    afterwards."""
    root = logging.getLogger("needle_py")
    handlers = [
        _Console("stdout", lambda n: n == logging.INFO, logging.Formatter("%(message)s")),
        _Console("stderr", lambda n: n != logging.INFO, _Prefixed()),
    ]
    before = root.level, root.propagate
    root.setLevel(logging.ERROR if quiet else logging.DEBUG if verbose else logging.INFO)
    root.propagate = False  # shown here once, not again by an application's own root handlers
    for h in handlers:
        root.addHandler(h)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _log_warning
            yield
    finally:
        for h in handlers:
            root.removeHandler(h)
        root.setLevel(before[0])
        root.propagate = before[1]


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(words)
    with console_logging(args.quiet, args.verbose):
        return _main(words, args)


def _main(words: list[str], args: argparse.Namespace) -> int:
    rc = 1
    try:
        if getattr(args, "config", None) is not None:
            # Again, the recorded settings as run's defaults: the switches given replace them.
            args = build_parser(_config_defaults(args.config)).parse_args(words)
        args.command_line = ["needle-plan", *words]
        log.debug("command line: %s", " ".join(args.command_line))
        _check_options(args)
        if args.jobs is not None:
            # Read by rayon when its pool starts, which is at the first parallel call below.
            os.environ["RAYON_NUM_THREADS"] = str(args.jobs)
        rc = args.func(args)
        return rc
    except (UserError, ValueError, FileNotFoundError) as err:
        log.error("%s", err)
        rc = 2
        return rc
    except KeyboardInterrupt:
        print("needle-plan: interrupted", file=sys.stderr)  # not an error of the command's
        rc = 130
        return rc
    finally:
        if rc != 0:
            _remove_created_dirs()
        _created_dirs.clear()


if __name__ == "__main__":
    sys.exit(main())
