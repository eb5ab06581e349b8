"""Every experiment runs end to end (on the small scene, few plans and runs) and writes its report
and result.json; the error statistics are the usual ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mc_cases import linear_loop_rate
from needle_py import Scene
from needle_py.apps.cli import main
from needle_py.apps.experiments import DATA_EXPERIMENTS, EXPERIMENTS, error_stats, run_experiment
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.validation.montecarlo import monte_carlo
from planned import first_candidates, first_controllers
from stats import (
    ACCURACY_CLAIMS,
    BASELINE_CLAIMS,
    PER_PLAN_Z,
    Z_TEST,
    detectable_mae,
    detectable_mean_shift,
    mae_bound,
    mae_range,
    mean_error_bounds,
    rate_se,
)


def test_error_statistics() -> None:
    s = error_stats([0.5, 0.7, 0.2], [0.4, 0.8, 0.2])
    assert s["mae"] == pytest.approx(0.2 / 3)
    assert s["bias"] == pytest.approx(0.0, abs=1e-15)
    assert s["max"] == pytest.approx(0.1)
    assert s["spread"] == pytest.approx(np.std([0.1, -0.1, 0.0], ddof=1))


@pytest.fixture(scope="module")
def experiment_report(tmp_path_factory):
    """Each experiment's report on the small scene (seed 0, 2 plans, 30 runs), run once per module
    in a folder of its own: the tests below read what it wrote."""
    done: dict[str, Path] = {}

    def report(name: str) -> Path:
        if name not in done:
            out = tmp_path_factory.mktemp(name)
            done[name] = run_experiment(
                name, out, seed=0, scene=Scene.builtin("small"), n_plans=2, runs=30, budget=20
            )
        return done[name]

    return report


# The experiments on a scene; medrad reads a directory of cases instead (tests/test_medrad.py).
@pytest.mark.parametrize("name", sorted(set(EXPERIMENTS) - set(DATA_EXPERIMENTS)))
def test_each_experiment_writes_its_report(name, experiment_report) -> None:
    report = experiment_report(name)
    tmp_path = report.parent
    text = report.read_text()
    assert text.startswith("# ") and "|" in text
    data = json.loads((tmp_path / "result.json").read_text())
    assert data["experiment"] == name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    for line in text.splitlines():
        if line.startswith("!["):
            assert (tmp_path / line.split("(")[1].rstrip(")")).is_file()


def test_accuracy_table_has_every_method_and_noise_model(experiment_report) -> None:
    tmp_path = experiment_report("accuracy").parent
    summary = json.loads((tmp_path / "result.json").read_text())["summary"]
    combos = {(r["noise_model"], r["mc_mode"], r["method"]) for r in summary}
    assert combos == {
        (m, mode, method)
        for m, mode in [("persistent", "persistent"), ("per_stage", "persistent"), ("per_stage", "per_stage")]
        for method in ("truncated", "boole", "lqgmp")
    }
    # Each summary line is the statistics of its rows, recomputed here from the per-plan records.
    rows = json.loads((tmp_path / "result.json").read_text())["rows"]
    for r in summary:
        sel = [row for row in rows if row["noise_model"] == r["noise_model"] and f"mc_{r['mc_mode']}" in row]
        truth = [row[f"mc_{r['mc_mode']}"]["success_rate"] for row in sel]
        e = np.array([row[r["method"]] for row in sel]) - np.array(truth)
        assert r["n"] == len(sel) == 2
        assert r["mae"] == pytest.approx(np.mean(np.abs(e)), abs=1e-15) and r["bias"] == pytest.approx(
            np.mean(e), abs=1e-15
        )
        assert r["max"] == pytest.approx(np.max(np.abs(e)), abs=1e-15)
        assert r["ms"] == pytest.approx(np.mean([row[f"{r['method']}_ms"] for row in sel]))
    for row in rows:
        for mode in ("persistent", "per_stage"):
            if f"mc_{mode}" in row:
                v = row[f"mc_{mode}"]
                assert v["n_runs"] == 30 and v["success_rate"] == v["counts"]["success"] / 30


def test_bad_experiment_options_name_the_field(tmp_path) -> None:
    with pytest.raises(ValueError, match="runs"):
        run_experiment("accuracy", tmp_path, runs=0)
    with pytest.raises(ValueError, match="colour"):
        run_experiment("accuracy", tmp_path, colour=3)
    assert main(["experiment", "accuracy", "--runs", "0", "--out", str(tmp_path / "x")]) == 2


# The accuracy table's persistent row (stats.ACCURACY_CLAIMS: MAE 1.6 points, spread 2.3, bias +0.7
# against the simulator over the planner's candidates, seed 0; stats.BASELINE_CLAIMS: Boole 10.7,
# LQG-MP 20.1); "about 1 point" of the error is the estimator against its own linear closed loop (the
# independent study below the table). A per-plan allowance from an MAE m: the error of a Gaussian
# with mean |e| = m has sd m·√(π/2), and 99% of plans lie within 2.58 of those.
ACCURACY = ACCURACY_CLAIMS[("tissue", "persistent")]
ACCURACY_MAE, ACCURACY_SPREAD, ACCURACY_BIAS = ACCURACY["mae"], ACCURACY["spread"], ACCURACY["bias"]
LINEAR_MAE = 0.010
LINEAR_PER_PLAN = PER_PLAN_Z * LINEAR_MAE * np.sqrt(np.pi / 2)
#: Candidates and closed-loop runs of the accuracy check: 24 x 2,000 detect a 2.4-point shift of
#: the mean error with 90% power (issue 27), asserted from the measured standard errors.
ACCURACY_PLANS, ACCURACY_RUNS = 24, 2000
DETECTABLE_SHIFT = 0.024


@pytest.mark.slow
def test_the_accuracy_table_on_24_candidates() -> None:
    """The accuracy table's persistent row at its precision: the planner's first 24 candidates of the
    default scene (seed 0, as `needle-plan experiment accuracy`, whose 20 are the first 20 of these),
    persistent controller and Monte Carlo, tissue-frame imaging, 2,000 closed-loop runs each (seed 1,
    not the table's), and the three estimates of each plan against the same runs.

    - Truncated: the MAE within the claimed 1.6 points plus sampling (stats.mae_bound: the claim's
      plan-to-plan spread of 2.3 points over 24 plans and the Monte-Carlo noise, about 3.4 points),
      the mean signed error within the claimed +0.7 ± 3.29 sd (stats.mean_error_bounds, about ±1.7).
      Power (asserted, from the measured standard errors): a shift of the mean error by 2.4 points
      fails with 90% (stats.detectable_mean_shift), and an MAE of about 4.2 points (printed).
    - Boole and LQG-MP (stats.BASELINE_CLAIMS: 10.7 and 20.1 points, no spread stated, taken as
      MAE·√(π/2)): each MAE within its claim ± what 24 plans and the runs allow, on both sides, so
      a baseline that got better or worse than the table says fails (wide, for want of a stated
      spread: about [5, 17] and [10, 31]); and the truncated MAE below each.

    Measured (seed 1, on a machine shared with a benchmark, 2.5 min with the planning): truncated MAE
    1.52 points (bound 3.21, detectable 3.6), mean error +0.67 (allowed [−0.93, +2.33], detectable
    shift 2.27); Boole 12.3 (mean error −11.1), LQG-MP 21.5 (−20.5). Both baselines are pessimistic
    on most plans, but their errors are too heavy-tailed (sd 17 points for Boole) for 24 plans to
    assert it beyond Z_TEST."""
    scene, sim, plans = first_candidates("default", ACCURACY_PLANS)  # planned once per test run
    controllers = first_controllers("default", ACCURACY_PLANS)
    errors: dict[str, list[float]] = {m: [] for m in ("truncated", "boole", "lqgmp")}
    ses: list[float] = []
    for plan, pc in zip(plans, controllers, strict=True):
        mc = monte_carlo(sim, plan, pc, ACCURACY_RUNS, seed=1)
        for method, e in errors.items():
            e.append(plan_success_probability(pc, scene, method=method).probability - mc.success_rate)
        ses.append(rate_se(mc.success_rate, mc.n_runs))
    e = {m: np.array(v) for m, v in errors.items()}
    mae = {m: float(np.mean(np.abs(v))) for m, v in e.items()}
    bound = mae_bound(ACCURACY_MAE, ACCURACY_SPREAD, ses)
    lo, hi = mean_error_bounds(ACCURACY_BIAS, ACCURACY_SPREAD, ses)
    shift = detectable_mean_shift(ACCURACY_SPREAD, ses)
    line = (
        f"truncated MAE {100 * mae['truncated']:.2f} points (claim 1.6, bound {100 * bound:.2f}, detectable "
        f"{100 * detectable_mae(ACCURACY_MAE, ACCURACY_SPREAD, ses):.1f}), mean error "
        f"{100 * e['truncated'].mean():+.2f} (claim +0.7, allowed [{100 * lo:+.2f}, {100 * hi:+.2f}], detectable "
        f"shift {100 * shift:.2f})"
    )
    for method in ("boole", "lqgmp"):
        claim = BASELINE_CLAIMS[method]
        b_lo, b_hi = mae_range(claim, claim * np.sqrt(np.pi / 2), ses)
        line += f"; {method} MAE {100 * mae[method]:.1f} (claim {100 * claim:.1f}, allowed [{100 * b_lo:.1f}, {100 * b_hi:.1f}]), mean error {100 * e[method].mean():+.1f}"
    print(line)
    assert len(plans) == ACCURACY_PLANS
    assert shift <= DETECTABLE_SHIFT
    assert mae["truncated"] <= bound
    assert lo <= e["truncated"].mean() <= hi
    for method in ("boole", "lqgmp"):
        claim = BASELINE_CLAIMS[method]
        b_lo, b_hi = mae_range(claim, claim * np.sqrt(np.pi / 2), ses)
        assert b_lo <= mae[method] <= b_hi, method
        assert mae["truncated"] < mae[method], method


@pytest.mark.slow
def test_the_estimate_against_its_own_linear_closed_loop() -> None:
    """The split of the accuracy table's error: the truncated estimate against the controller's own
    linear closed loop sampled 40,000 times with the true polygons (se <= 0.25 points) on the
    planner's first 8 candidates of the default scene (3 of them collide in 40-45% of the runs): per
    plan within 3.2 points (the "about 1 point" read as a Gaussian error, 2.58 sd), the MAE within 1
    point plus sampling (about 2.0) and the mean error within ±1.5 points (detectable bias with 90%
    power: 2.1 points). Three of the 8 estimates sit at 0.99-1.0, where a bias clipped to [0, 1]
    cannot show: 3 points added to the estimate and clipped moved the mean error to +1.2 here and
    passed (tests/test_probability.py's exact checks catch it)."""
    scene, sim, plans = first_candidates("default", 8)  # planned once per test run
    errors_lin, ses_lin = [], []
    for i, (plan, pc) in enumerate(zip(plans, first_controllers("default", 8), strict=True)):
        estimate = plan_success_probability(pc, scene).probability
        linear, se_lin = linear_loop_rate(pc, scene, plan, 40_000, seed=i)
        print(f"plan {i}: estimate {estimate:.4f}, linear loop {linear:.4f} ± {se_lin:.4f}")
        errors_lin.append(estimate - linear)
        ses_lin.append(se_lin)
    e_lin = np.array(errors_lin)
    mae_lin = float(np.mean(np.abs(e_lin)))
    bound_lin = mae_bound(LINEAR_MAE, LINEAR_MAE * np.sqrt(np.pi / 2), ses_lin)
    lo, hi = mean_error_bounds(0.0, LINEAR_MAE * np.sqrt(np.pi / 2), ses_lin)
    print(
        f"vs linear loop: MAE {100 * mae_lin:.2f} (bound {100 * bound_lin:.2f}), bias {100 * e_lin.mean():+.2f} "
        f"(allowed [{100 * lo:+.2f}, {100 * hi:+.2f}], detectable shift "
        f"{100 * detectable_mean_shift(LINEAR_MAE * np.sqrt(np.pi / 2), ses_lin):.1f}), "
        f"largest {100 * np.abs(e_lin).max():.2f}"
    )
    assert np.all(np.abs(e_lin) <= LINEAR_PER_PLAN + Z_TEST * np.array(ses_lin))
    assert mae_lin <= bound_lin
    assert lo <= e_lin.mean() <= hi


def test_an_iteration_budget_plans_the_same_on_a_slow_machine(tmp_path, monkeypatch) -> None:
    """``max_iterations`` without ``budget``: no wall-time limit, so a seed's experiment plans the
    same on a machine 10,000 times slower (a clock that runs that fast); the CLI switch reaches it.
    Small scene, seed 3: 250 expansions find one plan."""
    from needle_py.planning import planner as planning

    def records(name: str) -> dict:
        run_experiment(
            "selection",
            tmp_path / name,
            seed=3,
            scene=Scene.builtin("small"),
            n_plans=3,
            runs=10,
            max_iterations=250,
        )
        return json.loads((tmp_path / name / "result.json").read_text())["records"]

    reference = records("fast")
    real = planning.time.perf_counter
    monkeypatch.setattr(planning.time, "perf_counter", lambda: 1e4 * real())
    slow = records("slow")
    monkeypatch.undo()
    assert slow == reference and reference["shortest"]["length_mm"] > 0
    assert (
        main(["experiment", "selection", "small", "--max-iterations", "0", "--out", str(tmp_path / "x")]) == 2
    )
    with pytest.raises(ValueError, match="max_iterations"):
        run_experiment("selection", tmp_path / "bad", max_iterations=1.5)


# docs/experiments.md, the deformation experiment on the default scene (`needle-plan experiment
# deformation --n-plans 8 --runs 2000`, tissue-frame imaging), open loop: planning with the deformation
# model validates "8-9 points" better than planning rigid (seed 0: 0.702 against 0.615), "the rigid
# model's own open-loop estimate is 13-16 points too high while the deformation model's is within
# 1-1.3".
DEFORMATION_GAIN = (0.08, 0.09)
RIGID_EXCESS = (0.13, 0.16)
DEFORMABLE_ERROR = 0.013
#: Open-loop runs per chosen plan: at 1,500 a gain of 0 fails with 90% power (2,000, the docs', would
#: reproduce their rates to the run, for 15 s more).
DEFORMATION_RUNS = 1500


@pytest.mark.slow
def test_open_loop_the_deformation_model_plans_better_than_the_rigid_one() -> None:
    """The deformation experiment's open loop on the default scene, planner seed 0 (one of the docs'
    two seeds), done as `experiments.deformation` does it, on tests/planned.py's shared candidates:
    each model's 8 candidates (planned in its own tissue model), their persistent tissue-frame
    controllers designed in that model, the plan with the highest open-loop estimate, validated by
    DEFORMATION_RUNS open-loop runs in the deforming tissue (seed 1, the experiment's, both plans).
    Each figure within its stated range plus Z_TEST standard errors (stats.rate_se; the gain's se as
    two independent rates', an overstatement under the common seed):

    - the gain, deformable − rigid validated success, within 8-9 points ± Z_TEST se (se ≈ 1.7
      points): a gain of 0 (planning rigid costs nothing open loop) fails with 90% power;
    - the rigid model's own estimate minus its validation within 13-16 points + Z_TEST se
      (stats.assert_rate_agrees about 14.5, allowance 1.5): an excess 5.7 points outside the range
      fails with 90% power;
    - the deformation model's estimate within 1.3 points of its validation + Z_TEST se: detectable,
      an error of 6.6 points.

    The docs' second seed would double the cost; `needle-plan experiment deformation --n-plans 8
    --runs 2000` gives both seeds at the docs' runs."""
    from needle_py import Simulator
    from needle_py.pipeline.workflow import rebase
    from needle_py.planning.planner import PlannerSettings, plan_candidates
    from stats import assert_rate_agrees, detectable_rate_difference

    scene, sim, plans = first_candidates("default", 8)  # planned once per test run
    rigid_sim = Simulator(scene, rigid=True)
    rigid = plan_candidates(scene, PlannerSettings(8, 120.0), seed=0, simulator=rigid_sim, rigid=True)
    assert rigid.status == "found" and len(rigid.plans) == 8
    candidates = {
        "deformable": list(zip(plans, first_controllers("default", 8), strict=True)),
        "rigid": [(p, design_controller(linearize(rigid_sim, p), scene, "persistent")) for p in rigid.plans],
    }
    chosen = {}
    for model, pairs in candidates.items():
        estimates = [plan_success_probability(pc, scene, loop="open").probability for _, pc in pairs]
        best = max(range(len(estimates)), key=lambda i: (estimates[i], -i))
        plan = pairs[best][0] if model == "deformable" else rebase(pairs[best][0], sim)  # as the pipeline
        mc = monte_carlo(sim, plan, None, DEFORMATION_RUNS, 1, loop="open")
        chosen[model] = (estimates[best], int(mc.counts["success"]))
    n = DEFORMATION_RUNS
    (est_d, k_d), (est_r, k_r) = chosen["deformable"], chosen["rigid"]
    rate_d, rate_r = k_d / n, k_r / n
    gain = rate_d - rate_r
    se_gain = float(np.hypot(rate_se(rate_d, n), rate_se(rate_r, n)))
    print(
        f"open loop, seed 0: deformable estimate {est_d:.3f} / validated {rate_d:.4f}, rigid {est_r:.3f} / "
        f"{rate_r:.4f}; gain {100 * gain:+.1f} points (se {100 * se_gain:.1f}); rigid excess "
        f"{100 * (est_r - rate_r):+.1f} (detectable off the range by {100 * detectable_rate_difference(rate_r, n):.1f}), "
        f"deformable error {100 * (est_d - rate_d):+.1f} (detectable "
        f"{100 * detectable_rate_difference(rate_d, n, DEFORMABLE_ERROR):.1f})"
    )
    assert DEFORMATION_GAIN[0] - Z_TEST * se_gain <= gain <= DEFORMATION_GAIN[1] + Z_TEST * se_gain, gain
    centre, half = (RIGID_EXCESS[0] + RIGID_EXCESS[1]) / 2, (RIGID_EXCESS[1] - RIGID_EXCESS[0]) / 2
    assert_rate_agrees(est_r - centre, k_r, n, half, what="rigid estimate less the stated excess")
    assert_rate_agrees(est_d, k_d, n, DEFORMABLE_ERROR, what="deformable open-loop estimate")
