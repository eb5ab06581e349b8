"""Hostile input (issue 16): bounded sizes, no silent non-finite numbers, duplicate triangles,
polygon messages, a linearisation at the edge of ν's range, and the CLI's promises (exit 2 with
one line naming the option or the user's path, before any long work; nothing left behind).

Each test here failed before its fix; the closing note of issue 16 lists the faults planted."""

from __future__ import annotations

import fcntl
import os
import pty
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import needle_py
from needle_py import Scene, Simulator, _core
from needle_py.apps.cli import main
from needle_py.estimation.linearization import linearize
from needle_py.estimation.probability import LinearGaussianLoop, success_probability_linear
from needle_py.planning.planner import Plan
from needle_py.tissue.fem import mesh_polygon, solve_static
from needle_py.tissue.scene import MAX_MESH_NODES

SQUARE_NODES = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
SQUARE_TRIS = np.array([[0, 1, 2], [0, 2, 3]])


def _square_solve(**overrides):
    args = {
        "nodes": SQUARE_NODES,
        "triangles": SQUARE_TRIS,
        "youngs_modulus": 1.0,
        "poisson_ratio": 0.3,
        "fixed_nodes": [0, 3],
        "nodal_forces": np.array([[0, 0], [0.1, 0], [0.1, 0], [0, 0]], float),
    }
    args.update(overrides)
    return solve_static(**args)


# -- one size guard, in the core -------------------------------------------------------------


def test_the_scene_guard_is_the_cores() -> None:
    assert MAX_MESH_NODES == _core.MAX_NODES == 200_000
    assert _core.MAX_TRIANGLES == 2 * _core.MAX_NODES


def test_mesher_refuses_a_mesh_beyond_the_node_limit_before_building_it() -> None:
    # 100 x 80 mm at 0.05 mm would be ~6 million nodes (2.3 GB, 14 s): refused from the estimate.
    with pytest.raises(ValueError, match=r"element_size: too small.*limit of 200000"):
        mesh_polygon([[0, 0], [100, 0], [100, 80], [0, 80]], 0.05)
    # A long thin strip: few interior nodes, but its boundary alone is over the limit.
    with pytest.raises(ValueError, match=r"element_size: too small"):
        mesh_polygon([[0, 0], [1e5, 0], [1e5, 1e-3], [0, 1e-3]], 0.5)
    nodes, _ = mesh_polygon([[0, 0], [100, 0], [100, 80], [0, 80]], 1.0)
    assert 10_000 < len(nodes) < _core.MAX_NODES


def test_user_meshes_beyond_the_limits_are_refused() -> None:
    n = _core.MAX_NODES + 1
    nodes = np.zeros((n, 2))
    with pytest.raises(ValueError, match=r"^mesh\.nodes: 200001 nodes, more than the limit"):
        solve_static(nodes, SQUARE_TRIS, 1.0, 0.3, [0], np.zeros((n, 2)))
    tris = np.tile(SQUARE_TRIS, (_core.MAX_TRIANGLES // 2 + 1, 1))
    with pytest.raises(ValueError, match=r"^mesh\.triangles: 400002 triangles, more than the limit"):
        solve_static(SQUARE_NODES, tris, 1.0, 0.3, [0], np.zeros((4, 2)))


def test_duplicate_triangles_are_rejected_not_stiffer() -> None:
    u = _square_solve()
    assert np.isfinite(u).all()
    for dup in ([0, 1, 2], [1, 2, 0]):  # the same triangle, also rotated
        with pytest.raises(ValueError, match=r"^mesh\.triangles: triangle 2 repeats triangle 0"):
            _square_solve(triangles=np.vstack([SQUARE_TRIS, [dup]]))


# -- non-finite results raise ----------------------------------------------------------------


def test_a_youngs_modulus_that_underflows_is_a_value_error() -> None:
    with pytest.raises(ValueError, match=r"^youngs_modulus: .*overflows"):
        _square_solve(youngs_modulus=5e-324)


def test_forces_that_overflow_the_displacement_are_a_value_error() -> None:
    forces = np.array([[0, 0], [-1e308, 0], [-1e308, 0], [0, 0]])
    with pytest.raises(ValueError, match=r"^nodal_forces: .*overflows"):
        _square_solve(nodal_forces=forces)


def test_a_step_that_overflows_is_a_runtime_error(sim: Simulator) -> None:
    y = sim.step(sim.initial_state(), [2.0, 0.0])
    with pytest.raises(RuntimeError, match="not finite"):
        sim.step(y, [2.0, 0.0], {"youngs_modulus": 5e-324})


def test_a_monte_carlo_whose_feedback_overflows_is_a_runtime_error() -> None:
    """Finite gains of 1e300 overflow the filter within a few stages: the core's Monte Carlo says so,
    a RuntimeError naming the stage, with full steps and on the condensed band, instead of runs
    whose deviations are NaN (model §8; fails with the core's error replaced by NaN runs)."""
    import dataclasses

    from needle_py.estimation.controller import design_controller
    from needle_py.validation.montecarlo import monte_carlo

    scene = Scene.builtin("small")
    sim = Simulator(scene)
    plan = Plan.from_controls(sim, np.c_[np.full(13, 2.6), np.r_[[0.6] * 6, [-0.2] * 7]])
    pc = design_controller(linearize(sim, plan), scene, "persistent")
    assert np.isfinite(monte_carlo(sim, plan, pc, 4, seed=0).final_deviation).all()
    c = pc.controller
    bad = dataclasses.replace(pc, controller=dataclasses.replace(c, K=np.asarray(c.K) * 1e300))
    for solver in ("full", "condensed"):
        with pytest.raises(RuntimeError, match=r"^monte_carlo: .* stage \d+ is not finite"):
            monte_carlo(sim, plan, bad, 4, seed=0, solver=solver)


def test_estimator_overflow_is_a_runtime_error_not_a_probability_with_nan_moments() -> None:
    # Finite inputs: F = 1e200 I squares to 1e400 in the covariance after one stage.
    N, T = 4, 3
    F = np.tile(1e200 * np.eye(N), (T, 1, 1))
    G = np.tile(np.eye(N), (T, 1, 1))
    constraints = [(np.array([[1.0, 0.0]]), np.array([1.0]))] * (T + 1)
    for method in ("truncated", "boole", "lqgmp"):
        with pytest.raises(RuntimeError, match=r"stage 1: .*not finite"):
            success_probability_linear(
                LinearGaussianLoop(F, G, np.eye(N), np.eye(N)), constraints, method=method
            )
    with pytest.raises(RuntimeError, match=r"G Q Gᵀ is not finite"):
        success_probability_linear(
            LinearGaussianLoop(np.tile(np.eye(N), (T, 1, 1)), 1e200 * G, np.eye(N), np.eye(N)), constraints
        )


# -- polygons --------------------------------------------------------------------------------


def test_a_bow_tie_is_self_intersecting_not_zero_area() -> None:
    with pytest.raises(ValueError, match=r"^polygon: is self-intersecting"):
        mesh_polygon([[0, 0], [1, 1], [1, 0], [0, 1]], 0.3)
    with pytest.raises(ValueError, match=r"^polygon: has zero area"):
        mesh_polygon([[0, 0], [1, 0], [2, 0]], 0.3)


def test_tiny_and_huge_coordinates_get_a_clear_message() -> None:
    with pytest.raises(ValueError, match=r"^polygon: vertex 1 has coordinate 1e-269.*round it to 0"):
        mesh_polygon([[0, 0], [10, 1e-269], [10, 10], [0, 10]], 1.0)
    with pytest.raises(ValueError, match=r"^polygon: coordinate 1e300 mm is beyond the limit"):
        mesh_polygon([[0, 0], [1e300, 0], [0, 1e300]], 1e299)
    with pytest.raises(ValueError, match=r"^tissue\.polygon: .*self-intersecting"):
        d = Scene.default().to_dict()
        d["tissue"]["polygon"] = [[0, 0], [100, 80], [100, 0], [0, 80]]
        Simulator(Scene.from_dict(d))


# -- finite differences stay inside ν's range ------------------------------------------------

CONTROLS = np.array([[2.0, 0.0]] * 6 + [[2.0, 0.5]] * 4)


@pytest.mark.parametrize("nu", [0.4999, -0.9999])
def test_linearisation_at_the_edge_of_the_poisson_ratio_range(scene: Scene, nu: float) -> None:
    """A valid ν next to a bound linearises (the difference in ν stays inside (-1, 0.5)) and its Φ
    column agrees with a central difference of half-width 1e-6, inside the range too. That
    reference is converged: at ν = 0.4999 central differences of half-width 3e-5, 1e-5, 3e-6
    differ from it by 11, 1.2, 0.09 on a column of 450 (quadratic convergence), so it is within
    ~0.01 of the derivative. The 2% bound fails the one-sided difference with the nominal 1e-4
    step on the far side (9% off) and admits the core's central step of (0.5 − ν)/10 (0.3%)."""
    sim = Simulator(scene.with_changes(tissue={"poisson_ratio": nu}))
    plan = Plan.from_controls(sim, CONTROLS)
    lin = linearize(sim, plan)
    phi_nu = lin.Phi[:, :, 1]
    assert np.isfinite(phi_nu).all() and np.isfinite(lin.S).all()
    d = 1e-6
    plus = sim.rollout(sim.initial_state(), CONTROLS, {"poisson_ratio": nu + d})
    minus = sim.rollout(sim.initial_state(), CONTROLS, {"poisson_ratio": nu - d})
    ref = np.array([(sim.reduced(p) - sim.reduced(m)) / (2 * d) for p, m in zip(plus, minus, strict=True)])
    scale = np.abs(ref).max()
    assert scale > 0
    err = np.abs(phi_nu - ref).max()
    print(f"nu={nu}: |Phi_nu - central ref| = {err:.3g}, column max {scale:.3g}")
    assert err <= 0.02 * scale


# -- the command line ------------------------------------------------------------------------


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("needle-plan: error:") and "\n" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize(
    "args, option",
    [
        (["evaluate", "plans.npz", "--runs", "-5"], "--runs"),
        (["evaluate", "plans.npz", "--top", "0"], "--top"),
        (["simulate", "--seed", "-1"], "--seed"),
        (["plan", "--seed", "-1"], "--seed"),
        (["plan", "--n-plans", "0"], "--n-plans"),
        (["plan", "--budget", "-1"], "--budget"),
        (["plan", "--budget", "nan"], "--budget"),
        (["run", "default", "--runs", "-1"], "--runs"),
        (["demo", "--n-plans", "-3"], "--n-plans"),
        (["experiment", "accuracy", "--runs", "-2"], "--runs"),
        (["experiment", "accuracy", "--n-plans", "0"], "--n-plans"),
        (["simulate", "--jobs", "0"], "--jobs"),
        (["simulate", "--jobs", "100000"], "--jobs"),
    ],
)
def test_every_count_option_is_checked_and_named(args, option, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    _one_line_error(capsys, option)
    assert list(tmp_path.iterdir()) == []  # nothing written, no directory made


def test_plan_output_that_cannot_be_written_fails_at_once(tmp_path, capsys) -> None:
    # Root can write anywhere but into a read-only file system or under a regular file.
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    for target in ("/sys/plans.npz", str(blocker / "plans.npz")):
        assert main(["plan", "-o", target, "--budget", "60"]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""  # refused before planning (which prints its result)
        err = captured.err.strip()
        assert err.startswith("needle-plan: error: --output") and "\n" not in err and target in err, err
        assert ".needle-probe" not in err  # names the user's path, not a temporary file


def test_output_directory_under_a_file_names_the_users_path(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for command in (["simulate"], ["demo"], ["experiment", "accuracy"]):
        assert main([*command, "--out", str(blocker / "a" / "b")]) == 2
        _one_line_error(capsys, "--out", str(blocker / "a" / "b"))


def test_a_failed_run_leaves_no_empty_directories(tmp_path, capsys) -> None:
    controls = tmp_path / "u.txt"
    controls.write_text("2 0\nnan 0\n")
    out = tmp_path / "new" / "deep" / "out"
    assert main(["simulate", "--controls", str(controls), "--out", str(out)]) == 2
    _one_line_error(capsys, "controls")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u.txt"]


def _cli(*args: str, cwd: Path, stderr: int = subprocess.PIPE) -> subprocess.Popen:
    """``needle-plan`` in a fresh process that imports the package under test (where this process
    found it), run outside the source tree so that an uncompiled checkout cannot shadow it."""
    here = str(Path(needle_py.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    return subprocess.Popen(
        [sys.executable, "-m", "needle_py.apps.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
        cwd=cwd,
    )


def test_jobs_above_the_limit_is_refused_in_a_fresh_process(tmp_path) -> None:
    # In a subprocess: this process's thread pool already exists and would ignore --jobs.
    p = _cli("simulate", "--jobs", str(_core.MAX_THREADS + 1), "--out", str(tmp_path / "o"), cwd=tmp_path)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "--jobs" in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("jobs", ["1", str(_core.MAX_THREADS)])
def test_ctrl_c_exits_130_promptly_at_any_thread_count(tmp_path, jobs) -> None:
    # More plans than the budget can find: 20 take ~5 s now, and the process must still be planning.
    # Its stderr is a terminal, as a user's is, so that the planner's progress bar draws.
    master, terminal = pty.openpty()
    # A window size: tqdm draws nothing on a terminal 0 columns wide.
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    p = _cli(
        "plan",
        "-o",
        str(tmp_path / "plans.npz"),
        "--n-plans",
        "1000",
        "--budget",
        "120",
        "--jobs",
        jobs,
        cwd=tmp_path,
        stderr=terminal,
    )
    os.close(terminal)
    # Wait for the planner's progress bar (imported, meshed and planning) rather than a fixed time,
    # which a loaded machine can overrun.
    seen: list[str] = []
    planning = threading.Event()

    def read_stderr() -> None:
        while True:
            try:
                chunk = os.read(master, 1024)
            except OSError:  # the terminal's other end closed: the process ended
                break
            if not chunk:
                break
            seen.append(chunk.decode(errors="replace"))
            if not planning.is_set() and "plans:" in "".join(seen)[-256:]:
                planning.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        assert planning.wait(timeout=120), "".join(seen)
        time.sleep(0.5)  # inside the search
        assert p.poll() is None, "".join(seen)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    reader.join(timeout=10)
    os.close(master)
    err = "".join(seen)
    assert p.returncode == 130, err
    assert "interrupted" in err
    assert not (tmp_path / "plans.npz").exists()


# -- found by tests/test_fuzz.py -------------------------------------------------------------


def test_a_reduced_state_far_outside_the_tissue_is_a_value_error_not_a_hang(sim: Simulator) -> None:
    # Before: the friction quadrature along the moved segment had 1e300 / spacing pieces.
    y = sim.rollout(sim.initial_state(), [[2.0, 0.0]] * 2)[-1]
    x = sim.reduced(y)
    with pytest.raises(ValueError, match=r"^x: tip position .* outside the tissue"):
        sim.with_reduced(y, [1e300, x[1], x[2], x[3]])
    with pytest.raises(ValueError, match=r"^x: inserted length"):
        sim.with_reduced(y, [x[0], x[1], x[2], 1e300])
    near = sim.with_reduced(y, x + [1e-3, 0, 0, 0])  # what the linearisation does still works
    assert np.isfinite(near.displacements).all()


def test_monte_carlo_refuses_more_runs_than_it_can_hold() -> None:
    sim = Simulator(Scene.builtin("small"))
    plan = Plan.from_controls(sim, [[2.0, 0.0]] * 3)
    T, n, p = 3, 4, 2
    z = np.array([sim.observe(y) for y in plan.states])
    zeros = [np.zeros(s) for s in ((T, 2, n), (T, n, p), (T, n, n), (T, n, 2), (T + 1, p, n))]
    with pytest.raises(ValueError, match=r"^n_runs: .* more than"):
        sim._core.monte_carlo(
            plan.states[0],
            np.ascontiguousarray(plan.reduced),
            z,
            np.ascontiguousarray(plan.controls),
            *zeros,
            mode="persistent",
            sensor="tissue",
            seed=0,
            first_run=0,
            n_runs=2**40,
            keep_trajectories=0,
        )


def test_an_absurd_rayon_thread_count_is_refused_at_import(tmp_path: Path) -> None:
    """RAYON_NUM_THREADS set by hand is not `--jobs`: the core refuses more than MAX_THREADS when it is
    imported, naming the variable, before rayon would try to spawn them inside some later call."""
    import needle_py

    env = {
        **os.environ,
        "PYTHONPATH": str(Path(needle_py.__file__).parents[1]),
        "RAYON_NUM_THREADS": "100000",
    }
    out = subprocess.run(
        [sys.executable, "-c", "import needle_py._core"],
        env=env,
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode != 0
    assert "RAYON_NUM_THREADS: must be at most 256 threads, got 100000" in out.stderr
    env["RAYON_NUM_THREADS"] = "2"
    assert (
        subprocess.run([sys.executable, "-c", "import needle_py._core"], env=env, cwd=tmp_path).returncode
        == 0
    )
