"""Simulator runs a certificate needs against plain Monte Carlo, side by side in one run (issue 30,
item 3).

    python benchmarks/certify_efficiency.py [--default-plans 3] [--suite-plans 12] [--block3d-plans 0]
                                            [--rare-plans 10]
                                            [--rare-aim 5e-3] [--max-runs 5000] [--rare-max-runs 6000]
                                            [--seed 0]

Part 1, ±1 point. The default scene's candidates and the suite's plans (``certify_coverage.cases``:
the first candidate of each suite scene in turn), and with ``--block3d-plans`` the 3-D block's (rigid
tissue, the 3-D needle as a System), are certified by
:func:`needle_py.certification.certify` with its default method (importance sampling with the
linear control variate) to ``half_width=0.01`` at 95%, on at most ``--max-runs`` simulator runs in
four batches of 100, then of 250 (the first look after 200). Per plan: the runs it used (and whether it reached the width), its variance-reduction
factor VRF against plain Monte Carlo on as many runs, plain Monte Carlo's runs for ±1 point
z² p̂ (1 − p̂)/h² with p̂ the certified estimate, and the VRF-implied runs, that over VRF; beside them (``plain W``, ``ratio W``) the fewest
runs whose Wilson interval, plain Monte Carlo's own, is that narrow at p̂: the same away from 0 and
1, but about z²/(2h) ≈ 190 runs where the formula says none (p̂ ≈ 1). The
certified runs are those used where the width was reached, the larger of those used and the
VRF-implied ones where the budget ran out. Aim: median plain/certified ≥ 10x. Beside them, what
limits the control variate: the share of the certificate's runs on which the linear closed loop's
outcome is the simulator's (``agree%``) and the runs the simulator failed and the linear loop passed
(``miss``); and the linear runs its mean took (``linear``).

Part 2, rare failures. The small scene's candidates with every uncertainty scaled down until the
truncated failure probability is at most ``--rare-aim`` (``certify_coverage.cases("rare")``), certified
to ``relative_width=0.15`` of the failure probability q at 95% on at most ``--rare-max-runs`` runs.
Plain Monte Carlo's runs for ±15% of q at 95% are z² (1 − q̂)/(q̂ 0.15²) (≈ 170,000 at q = 10⁻³);
for a 15% coefficient of variation, the issue's "about 44,000 runs", (1 − q̂)/(q̂ 0.15²) (z = 1).
Both need the same standard error up to the factor z², so the ratio plain/certified is one number for
both (the certificate's VRF-implied runs scale by z² too; its runs used by about that, apart from
the batches and its ``min_failures``). Aim: median ≥ 20x, over the plans whose certified q is
at most 10⁻² and over those in 10⁻³–10⁻² (a plan the scaling left at a larger q is named and left
out; ``ratio W`` is ``ratio`` here).

Plain Monte Carlo is not run: its variance on N runs is p(1 − p)/N exactly, here at the certified
estimate (unbiased). One process, one seed; the runs use the core's threads.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from typing import Any

from certify_coverage import Case, cases, controller_and_estimate

from needle_py.certification import CertificationSettings, certify
from needle_py.validation.montecarlo import wilson_interval

HALF_WIDTH = 0.01
RELATIVE_WIDTH = 0.15
#: Part 2's medians: the plans whose certified failure probability is at most this, and those in
#: the band near 10⁻³ the issue asks about.
RARE_HIGH = 1e-2
RARE_BAND = (1e-3, 1e-2)


def wilson_runs(p: float, h: float, z: float) -> int:
    """The fewest plain Monte Carlo runs whose Wilson interval at success rate ``p`` has half-width
    at most ``h``: z² p (1 − p)/h² for p away from 0 and 1, about z²/(2h) at p = 1."""

    def half(n: int) -> float:
        lo, hi = wilson_interval(round(p * n), n, z)
        return 0.5 * (hi - lo)

    lo, hi = 1, 2
    while half(hi) > h:
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if half(mid) > h else (lo, mid)
    return hi


def _row(case: Case, settings: CertificationSettings) -> dict[str, Any]:
    """Certify ``case``'s plan with ``settings``; the runs it used and plain Monte Carlo's."""
    t0 = time.perf_counter()
    pc, _ = controller_and_estimate(case)
    c = certify(case.sim, case.plan, pc, settings)
    p = c.estimate
    q = 1 - p
    z2 = settings.z**2
    if settings.half_width is not None:
        plain = z2 * p * (1 - p) / settings.half_width**2
    else:
        plain = z2 * (1 - q) / (q * RELATIVE_WIDTH**2) if q > 0 else float("nan")
    vrf = c.variance_reduction
    implied = plain / vrf if vrf else float("nan")
    certified = float(c.runs) if c.ended == "reached" or not vrf else max(float(c.runs), implied)
    wilson = wilson_runs(p, settings.half_width, settings.z) if settings.half_width is not None else plain
    return {
        "plan": case.label,
        "p": p,
        "half": c.half_width,
        "runs": c.runs,
        "ended": c.ended,
        "vrf": vrf,
        "plain": plain,
        "plain_cv": plain / z2,
        "implied": implied,
        "certified": certified,
        "ratio": plain / certified if vrf else float("nan"),
        "wilson": wilson,
        "ratio_wilson": wilson / certified,
        "linear": c.linear_samples,
        # The linear loop's fit: its outcome the simulator's on this share of the runs (proposal's draws).
        "agree": float((c.success == c.linear_success).mean()),
        "sim_only": int((~c.success & c.linear_success).sum()),
        "seconds": time.perf_counter() - t0,
    }


def _print_row(r: dict[str, Any], rare: bool) -> None:
    vrf = f"{r['vrf']:7.1f}" if r["vrf"] else f"{'--':>7}"
    p = f"{1 - r['p']:9.2e}" if rare else f"{r['p']:9.4f}"
    extra = f" {r['plain_cv']:>8.0f}" if rare else f" {r['wilson']:>8.0f}"
    print(
        f"{r['plan']:>36} {p} {r['half']:7.4f} {r['runs']:>6} {r['ended']:>7} {vrf} {r['plain']:>8.0f}{extra} "
        f"{r['implied']:>8.0f} {r['certified']:>8.0f} {r['ratio']:>7.1f} {r['ratio_wilson']:>7.1f} {r['linear']:>7} "
        f"{100 * r['agree']:>6.1f} {r['sim_only']:>5} {r['seconds']:>5.0f}",
        flush=True,
    )


def _summary(name: str, rows: list[dict[str, Any]], aim: float) -> None:
    usable = [r for r in rows if r["vrf"]]
    if not usable:
        print(f"{name}: no plan with a variance-reduction factor")
        return
    median = statistics.median(r["ratio"] for r in usable)
    implied = statistics.median(r["plain"] / r["implied"] for r in usable)
    verdict = "met" if median >= aim else "MISSED"
    print(
        f"{name}: {len(usable)} of {len(rows)} plans; median plain/certified {median:.1f}x "
        f"(runs used, or VRF-implied where the budget ran out), median VRF {implied:.1f}x; "
        f"aim >= {aim:g}x {verdict}"
    )
    low = [r for r in usable if r["ratio"] < aim]
    if low:
        print(f"  below the aim on {len(low)}: " + "; ".join(f"{r['plan']} {r['ratio']:.1f}x" for r in low))
    if name.startswith("part 1"):
        wilson = statistics.median(r["ratio_wilson"] for r in rows)
        print(
            f"  against plain Monte Carlo's own (Wilson) interval, every plan: median {wilson:.1f}x "
            f"(aim >= {aim:g}x {'met' if wilson >= aim else 'MISSED'})"
        )
    skipped = [r["plan"] for r in rows if not r["vrf"]]
    if skipped:
        print(f"  no VRF (every run succeeded): {', '.join(skipped)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--default-plans", type=int, default=3)
    parser.add_argument("--suite-plans", type=int, default=12, help="the suite's scenes in turn")
    parser.add_argument("--block3d-plans", type=int, default=0, help="3-D: the built-in block, rigid")
    parser.add_argument("--rare-plans", type=int, default=10)
    parser.add_argument("--rare-aim", type=float, default=5e-3)
    parser.add_argument("--max-runs", type=int, default=5000)
    parser.add_argument("--rare-max-runs", type=int, default=6000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    t_start = time.perf_counter()
    print(
        f"machine: {platform.machine()} {platform.processor() or platform.platform()}, "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start; seed {args.seed}"
    )
    base = CertificationSettings(
        half_width=HALF_WIDTH, batch_size=250, max_runs=args.max_runs, seed=args.seed
    )

    def head(p: str, extra: str = "") -> str:
        return (
            f"{'plan':>36} {p:>9} {'±95%':>7} {'runs':>6} {'ended':>7} {'VRF':>7} {'plain':>8}{extra} "
            f"{'implied':>8} {'cert.':>8} {'ratio':>7} {'ratio W':>7} {'linear':>7} "
            f"{'agree%':>6} {'miss':>5} {'s':>5}"
        )

    print(f"\nPart 1: runs for ±{HALF_WIDTH:g} at 95% (p = success probability)")
    print(head("p", f" {'plain W':>8}"))
    part1: list[dict[str, Any]] = []
    families = (("default", args.default_plans), ("suite", args.suite_plans), ("block3d", args.block3d_plans))
    for family, count in families:
        for case in cases(family, count, args.seed):
            part1.append(_row(case, base))
            _print_row(part1[-1], rare=False)
    print(f"\nPart 2: runs for ±{RELATIVE_WIDTH:.0%} of q at 95% (q = failure probability; plain CV = z 1)")
    print(head("q", f" {'plain CV':>8}"))
    rare = dataclasses.replace(
        base, half_width=None, relative_width=RELATIVE_WIDTH, max_runs=args.rare_max_runs
    )
    part2: list[dict[str, Any]] = []
    for case in cases("rare", args.rare_plans, args.seed, rare_aim=args.rare_aim):
        part2.append(_row(case, rare))
        _print_row(part2[-1], rare=True)
    print()
    _summary(f"part 1 (±{HALF_WIDTH:g})", part1, 10.0)
    rare_rows = [r for r in part2 if 1 - r["p"] <= RARE_HIGH]
    _summary(f"part 2 (±{RELATIVE_WIDTH:.0%} of q), q <= {RARE_HIGH:g}", rare_rows, 20.0)
    _summary(
        f"part 2, q in {RARE_BAND[0]:g}-{RARE_BAND[1]:g}",
        [r for r in part2 if RARE_BAND[0] <= 1 - r["p"] <= RARE_BAND[1]],
        20.0,
    )
    left = [f"{r['plan']} (q = {1 - r['p']:.3g})" for r in part2 if 1 - r["p"] > RARE_HIGH]
    if left:
        print(f"  not rare, left out of part 2's medians: {', '.join(left)}")
    print(f"wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
