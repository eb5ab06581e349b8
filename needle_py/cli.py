"""``needle-plan``: the command line. User errors exit with code 2 and a one-line message."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .scene import Scene


class UserError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


def _load_scene(arg: str | None) -> Scene:
    if arg is None:
        return Scene.default()
    path = Path(arg)
    if path.suffix != ".toml" and not path.exists():
        return Scene.builtin(arg)  # a built-in scene by name, e.g. "walled"
    if not path.is_file():
        raise UserError(f"scene file not found: {arg}")
    return Scene.from_toml(path)


def _load_controls(path_arg: str) -> np.ndarray:
    path = Path(path_arg)
    if not path.is_file():
        raise UserError(f"controls file not found: {path_arg}")
    try:
        controls = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, delimiter=None if path.suffix != ".csv" else ",", ndmin=2)
    except Exception as err:
        raise UserError(f"{path_arg}: cannot read controls ({err})") from None
    if controls.ndim != 2 or controls.shape[1] != 2 or len(controls) == 0:
        raise UserError(f"{path_arg}: controls must be T rows of (insertion mm, curvature command), got shape {controls.shape}")
    return controls


def straight_insertion(scene: Scene, step: float = 2.0) -> np.ndarray:
    """Straight controls (c = 0) of ``step`` mm per stage, as deep as the target's far side."""
    n = scene.needle
    depth = float(np.dot(scene.target.centroid - n.entry, n.direction)) + (scene.target.radius or 0.0)
    stages = max(1, math.ceil(depth / step))
    return np.tile([step, 0.0], (stages, 1))


def cmd_simulate(args: argparse.Namespace) -> int:
    from .plots import save_simulation_figure
    from .simulator import Simulator

    scene = _load_scene(args.scene)
    controls = _load_controls(args.controls) if args.controls else straight_insertion(scene)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"cannot create output directory {out}: {err.strerror}") from None
    sim = Simulator(scene, rigid=args.rigid)
    states = sim.rollout(sim.initial_state(), controls)
    final = states[-1]
    moved = sim.target_displacement(final)
    tip = final.tip_pose
    print(f"scene {scene.name!r}: {len(sim.nodes)} nodes, {len(controls)} stages, inserted {final.inserted_length:.1f} mm"
          f"{' (rigid tissue)' if sim.rigid else ''}")
    print(f"target moved {moved:.2f} mm in the world")
    print(f"tip: world ({tip[0]:.2f}, {tip[1]:.2f}) heading {math.degrees(tip[2]):.1f} deg; "
          f"tissue frame ({final.tip_material[0]:.2f}, {final.tip_material[1]:.2f})")
    flags = [name for name in ("collided", "exited", "reached") if getattr(final, name)]
    if final.collided:
        obstacle = scene.obstacles[final.collision_obstacle].name
        flags[flags.index("collided")] = f"collided with {obstacle!r} in stage {final.collision_stage}"
    clamped = sum(s.clamped for s in states[1:])
    print("outcome: " + (", ".join(flags) if flags else "no collision, target not reached")
          + (f"; {clamped} controls clamped to their bounds" if clamped else ""))
    figure = save_simulation_figure(out / "simulation.png", sim, final)
    print(f"figure: {figure}")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from .planning import plan_candidates, save_plans

    scene = _load_scene(args.scene)
    out = Path(args.output)
    if out.suffix != ".npz":
        raise UserError(f"output: plans files end in .npz, got {out.name}")
    if not out.parent.is_dir():
        raise UserError(f"output directory does not exist: {out.parent}")
    result = plan_candidates(scene, args.n_plans, args.budget, args.seed, rigid=args.rigid, progress=True)
    print(f"{result.message} in {result.time_used:.1f} s ({result.iterations} expansions, {result.tree_size} nodes "
          f"in {result.trees} trees{'; rigid tissue' if args.rigid else ''})")
    if result.time_to_first is not None:
        print(f"first plan after {result.time_to_first:.2f} s")
    for i, p in enumerate(result.plans):
        print(f"  plan {i}: {p.n_stages} stages, {p.length:.1f} mm, ends at ({p.path[-1, 0]:.2f}, {p.path[-1, 1]:.2f})")
    if result.plans:
        save_plans(out, result.plans, scene)
        print(f"plans: {out}")
    return 0 if result.plans else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="needle-plan", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run a straight insertion (or given controls) and draw the deformed tissue")
    sim.add_argument("scene", nargs="?", help="scene TOML file or built-in scene name (default: the default scene)")
    sim.add_argument("--controls", help="controls file: T rows of (insertion mm, curvature command in [-1, 1]); .npy, .csv or whitespace text")
    sim.add_argument("--rigid", action="store_true", help="switch tissue deformation off")
    sim.add_argument("--out", default="out/simulate", help="output directory (default: out/simulate)")
    sim.set_defaults(func=cmd_simulate)
    plan = sub.add_parser("plan", help="plan candidate insertions with the RRT through the deforming tissue")
    plan.add_argument("scene", nargs="?", help="scene TOML file or built-in scene name (default: the default scene)")
    plan.add_argument("-o", "--output", default="plans.npz", help="plans file to write (.npz; default plans.npz)")
    plan.add_argument("--n-plans", type=int, default=20, help="distinct plans wanted (default 20)")
    plan.add_argument("--budget", type=float, default=60.0, help="time budget, s (default 60)")
    plan.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    plan.add_argument("--rigid", action="store_true", help="plan ignoring deformation (the baseline)")
    plan.set_defaults(func=cmd_plan)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UserError, ValueError, FileNotFoundError) as err:
        print(f"needle-plan: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
