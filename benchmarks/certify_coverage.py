"""Does the certificate's 95% interval cover the truth? Coverage of :func:`needle_py.certification.certify`
over many plans, against an independent plain Monte Carlo of each (issue 30, item 2).

    python benchmarks/certify_coverage.py [--plans 60] [--truth-runs 20000] [--rare-truth-runs 100000]
                                          [--half-width 0.02] [--relative-width 0.3] [--max-runs 2000]

Plans come from four families, ``--plans`` split evenly among them (each family's plans from its own
planner runs, seeded; the sensor alternates tissue / world):

* ``default``: candidates of the default scene;
* ``suite``: the first candidate of each suite scene in turn (planned on an iteration budget);
* ``soft``: candidates of the small scene at E/4 (a soft tissue, where the linear model is poor);
* ``rare``: the small scene's candidates with every uncertainty scaled down (:data:`RARE_SCALES`)
  until the truncated estimate puts the failure probability at or below 3·10⁻³ (the truth says where
  it landed; "aim missed" when even the smallest scale does not); certified to
  ``--relative-width`` of the failure probability instead of ``--half-width``;
* ``block3d``: candidates of the built-in 3-D block in rigid tissue (the 3-D needle as a System,
  its runs in the core on the chosen normals), not in the default ``--families``.

The rare set aims at 3·10⁻³ (:data:`RARE_AIM`; 10⁻² before, whose plans landed near 10⁻²).

Per plan: the certificate (``--max-runs`` budget, batches of 250, seed ``--seed``) and a plain
Monte Carlo of ``--truth-runs`` runs (``--rare-truth-runs`` for the rare set) on the core's own
streams, seed 10,000 + plan: independent draws.

What is counted. The truth t is itself a Monte Carlo, t = p + e with se_t, so even an exact 95%
interval p̂ ± z·se_c covers t with probability c = 2Φ(z·se_c/√(se_c² + se_t²)) − 1 < 95%, not 95%.
Two counts, each with its allowance:

* *covers*: t inside the interval; under calibration the count is Poisson-binomial with mean Σc and
  variance Σc(1 − c); the count is consistent with calibration if it is at least Σc − 1.645·√(Σc(1−c))
  (one-sided 5%, normal approximation);
* *covers, truth's error included*: |p̂ − t| ≤ z·√(se_c² + se_t²), which a calibrated certificate
  meets with probability 95% per plan; the count is consistent with ≥ 95% if at least the binomial
  allowance k_min, the largest k with P(Binomial(n, 0.95) < k) ≤ 5% (one-sided).

One process; the runs use the core's threads. Deterministic for the seed.

Measured (docs/benchmarks.md, "Certificate coverage"): ``--plans 75 --families
default,suite,soft,rare,block3d``, 1,810 s on 2 shared cores: 68 plans (the planners found 11 soft
and 12 rare of the 15 asked), the interval covered its truth on 64 (63.2 expected of a calibrated
one, given the truths' error; ≥ 59.8 at one-sided 5%), 66 with the truth's error included (binomial
allowance for 95%: ≥ 61). Earlier reduced studies (truths of 1,500–6,000 runs, 750-run budgets)
covered 41 of 48.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scipy import stats

from needle_py import Scene, Simulator
from needle_py.certification import CertificationSettings, certify
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.pipeline.workflow import assess_plan, rebase
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates
from needle_py.planning.planner3 import plan_candidates3
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.scene import suite_scene_names
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3
from needle_py.validation.montecarlo import monte_carlo

FAMILIES = ("default", "suite", "soft", "rare", "block3d")
SENSORS = ("tissue", "world")
#: Scale factors of the rare set's uncertainty, tried from the largest down.
RARE_SCALES = (0.6, 0.5, 0.4, 0.33, 0.25, 0.2, 0.15, 0.1)
#: The rare set aims at a failure probability at most this (by the truncated estimate).
RARE_AIM = 3e-3


@dataclass(frozen=True)
class Case:
    family: str
    label: str
    scene: Scene | Scene3
    sim: Simulator | NeedleSystem3
    plan: Plan
    sensor: str


def controller_and_estimate(case: Case) -> tuple[Any, float]:
    """The plan's controller and its truncated estimate (a System's, the 3-D needle's, as the
    pipeline assesses it)."""
    if isinstance(case.sim, Simulator):
        pc = design_controller(linearize(case.sim, case.plan, case.sensor), case.scene)
        return pc, plan_success_probability(pc, case.scene).probability
    pc, estimate, _, _ = assess_plan(case.sim, case.plan, sensor=case.sensor, baselines=())
    return pc, estimate.probability


def _plans(scene: Scene, sim: Simulator, n: int, seed: int, iterations: int | None = None) -> list[Plan]:
    settings = PlannerSettings(n, None, max_iterations=iterations) if iterations else PlannerSettings(n, 60.0)
    return list(plan_candidates(scene, settings, seed=seed, simulator=sim).plans)


def cases(family: str, count: int, seed: int, rare_aim: float = RARE_AIM) -> Iterator[Case]:
    """``count`` plans of ``family`` (module docstring); fewer if its planner finds fewer. The rare
    set scales its uncertainty down until the truncated failure probability is at most ``rare_aim``."""
    if count <= 0:
        return
    if family == "default":
        scene = Scene.default()
        sim = Simulator(scene)
        for i, plan in enumerate(_plans(scene, sim, count, seed)):
            yield Case(family, f"default #{i}", scene, sim, plan, SENSORS[i % 2])
    elif family == "suite":
        names = suite_scene_names()
        for i in range(count):
            name = names[i % len(names)]
            scene = Scene.builtin(name)
            sim = Simulator(scene)
            plans = _plans(scene, sim, 1, seed + i // len(names), iterations=60_000)
            if plans:
                yield Case(
                    family, f"{name} (seed {seed + i // len(names)})", scene, sim, plans[0], SENSORS[i % 2]
                )
    elif family == "soft":
        small = Scene.builtin("small")
        scene = small.replace_tissue(youngs_modulus=small.tissue.youngs_modulus / 4)
        sim = Simulator(scene)
        for i, plan in enumerate(_plans(scene, sim, count, seed)):
            yield Case(family, f"small E/4 #{i}", scene, sim, plan, SENSORS[i % 2])
    elif family == "rare":
        yield from _rare_cases(count, seed, rare_aim)
    elif family == "block3d":
        yield from _block3d_cases(count, seed)
    else:
        raise ValueError(f"family: one of {FAMILIES}, got {family!r}")


def _rare_cases(count: int, seed: int, rare_aim: float) -> Iterator[Case]:
    """The small scene's candidates (planned with seed + 1), each with its uncertainty scaled down
    until the truncated failure probability is at most ``rare_aim``."""
    small = Scene.builtin("small")
    for i, plan in enumerate(_plans(small, Simulator(small), count, seed + 1)):
        sensor = SENSORS[i % 2]
        for scale in RARE_SCALES:
            u = small.uncertainty
            # Every field of the uncertainty is a standard deviation.
            sigmas = {f.name: scale * getattr(u, f.name) for f in dataclasses.fields(u)}
            scene = small.replace_uncertainty(**sigmas)
            sim = Simulator(scene)
            # The same controls in the same tissue (only the uncertainty differs): the same path.
            here = rebase(plan, sim)
            pc = design_controller(linearize(sim, here, sensor), scene)
            aimed = 1 - plan_success_probability(pc, scene).probability <= rare_aim
            if aimed:
                break
        missed = "" if aimed else " (aim missed)"
        yield Case("rare", f"small #{i} noise x{scale:g}{missed}", scene, sim, here, sensor)


def _block3d_cases(count: int, seed: int) -> Iterator[Case]:
    """The 3-D block's candidates in rigid tissue, planned with seed + 1."""
    scene3 = Scene3.builtin("block3d")
    rigid = Simulator3(scene3, rigid=True)
    system = NeedleSystem3(rigid)
    settings = PlannerSettings(count, None, max_iterations=20_000, max_tree_iterations=1000, aim_inside=False)
    found = plan_candidates3(scene3, settings, seed=seed + 1, simulator=rigid, rigid=True)
    for i, p in enumerate(found.plans):
        plan = Plan.from_controls(system, p.controls)
        yield Case("block3d", f"block3d rigid #{i}", scene3, system, plan, SENSORS[i % 2])


def cover_probability(se_c: float, se_t: float, z: float) -> float:
    """P(|p̂ − t| ≤ z se_c) for a calibrated p̂ ~ N(p, se_c²) and a truth t ~ N(p, se_t²)."""
    if se_c <= 0:
        return 0.0
    return float(2 * stats.norm.cdf(z * se_c / math.hypot(se_c, se_t)) - 1)


def binomial_allowance(n: int, p: float = 0.95, alpha: float = 0.05) -> int:
    """The largest k with P(Binomial(n, p) < k) ≤ alpha: a count below k rejects p at level alpha."""
    k = 0
    while k <= n and stats.binom.cdf(k - 1, n, p) <= alpha:
        k += 1
    return k - 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plans", type=int, default=60, help="plans in all, split among the families")
    parser.add_argument("--truth-runs", type=int, default=20_000)
    parser.add_argument("--rare-truth-runs", type=int, default=100_000)
    parser.add_argument("--half-width", type=float, default=0.02)
    parser.add_argument("--relative-width", type=float, default=0.3)
    parser.add_argument("--max-runs", type=int, default=2000)
    parser.add_argument("--families", default=",".join(FAMILIES[:4]))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the per-plan rows as JSON here")
    args = parser.parse_args()
    families = [f for f in args.families.split(",") if f]
    per = [
        args.plans // len(families) + (1 if i < args.plans % len(families) else 0)
        for i in range(len(families))
    ]
    base = CertificationSettings(
        half_width=args.half_width, batch_size=250, max_runs=args.max_runs, seed=args.seed
    )
    z = base.z
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    print(
        f"{'plan':>34} {'sensor':>6} {'trunc':>6} {'certified [95%]':>22} {'runs':>5} {'ended':>7} "
        f"{'VRF':>5} {'truth ± se':>16} {'cov':>3} {'adj':>3} {'s':>5}",
        flush=True,
    )
    for family, count in zip(families, per, strict=True):
        for case in cases(family, count, args.seed):
            t0 = time.perf_counter()
            pc, trunc = controller_and_estimate(case)
            settings = (
                dataclasses.replace(base, half_width=None, relative_width=args.relative_width)
                if family == "rare"
                else base
            )
            c = certify(case.sim, case.plan, pc, settings)
            n_truth = args.rare_truth_runs if family == "rare" else args.truth_runs
            truth = monte_carlo(case.sim, case.plan, pc, n_truth, seed=10_000 + len(rows)).success_rate
            se_t = math.sqrt(max(truth * (1 - truth), 1.0 / n_truth) / n_truth)
            lo, hi = c.interval
            covers = lo <= truth <= hi
            adjusted = abs(c.estimate - truth) <= z * math.hypot(c.standard_error, se_t)
            row = {
                "family": family,
                "plan": case.label,
                "sensor": case.sensor,
                "truncated": trunc,
                "estimate": c.estimate,
                "interval": [lo, hi],
                "standard_error": c.standard_error,
                "runs": c.runs,
                "ended": c.ended,
                "variance_reduction": c.variance_reduction,
                "truth": truth,
                "truth_se": se_t,
                "truth_runs": n_truth,
                "covers": covers,
                "covers_adjusted": adjusted,
                "cover_probability": cover_probability(c.standard_error, se_t, z),
                "seconds": time.perf_counter() - t0,
            }
            rows.append(row)
            vrf = f"{c.variance_reduction:5.1f}" if c.variance_reduction is not None else f"{'--':>5}"
            print(
                f"{case.label:>34} {case.sensor:>6} {trunc:6.4f} {c.estimate:6.4f} [{lo:6.4f}, {hi:6.4f}] "
                f"{c.runs:>5} {c.ended:>7} {vrf} {truth:7.4f} ± {se_t:6.4f} {'yes' if covers else 'NO':>3} "
                f"{'yes' if adjusted else 'NO':>3} {row['seconds']:5.0f}",
                flush=True,
            )
    summarise(rows, time.perf_counter() - t_start)
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1))


def summarise(rows: list[dict[str, Any]], seconds: float) -> None:
    n = len(rows)
    if not n:
        print("no plans")
        return
    print()
    for family in dict.fromkeys(r["family"] for r in rows):
        fam = [r for r in rows if r["family"] == family]
        runs = sorted(r["runs"] for r in fam)
        print(
            f"{family:>8}: {len(fam)} plans, covers {sum(r['covers'] for r in fam)}, with the truth's error "
            f"{sum(r['covers_adjusted'] for r in fam)}; median runs {runs[len(runs) // 2]}, "
            f"budget spent on {sum(r['ended'] == 'budget' for r in fam)}"
        )
    k = sum(r["covers"] for r in rows)
    expected = sum(r["cover_probability"] for r in rows)
    spread = math.sqrt(sum(c * (1 - c) for c in (r["cover_probability"] for r in rows)))
    floor = expected - 1.645 * spread
    k_adj = sum(r["covers_adjusted"] for r in rows)
    k_min = binomial_allowance(n)
    print(
        f"covers the truth: {k}/{n} = {k / n:.1%}; a calibrated 95% interval would, given the truths' own "
        f"error, cover {expected:.1f} ({expected / n:.1%}), at least {floor:.1f} at one-sided 5%: "
        f"{'consistent' if k >= floor else 'NOT consistent'} with calibration"
    )
    print(
        f"covers with the truth's error included: {k_adj}/{n} = {k_adj / n:.1%}; binomial allowance for "
        f"95% at one-sided 5% with {n} plans: >= {k_min} ({k_min / n:.1%}): "
        f"{'consistent' if k_adj >= k_min else 'NOT consistent'} with >= 95% coverage"
    )
    print(f"{seconds:.0f} s")


if __name__ == "__main__":
    main()
