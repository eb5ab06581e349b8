//! Closed-loop Monte-Carlo validation of a 3-D plan (model §8, §14), as `montecarlo` in 2-D: runs
//! are independent ChaCha streams keyed by (seed, run index), in parallel with rayon, each
//! deterministic, so results do not depend on the thread count; a condensed band solves the
//! tissue along the plan when one is given.

use crate::condensed::{Band, CondensedSolver};
use crate::error::{check_finite, invalid, CoreError, Result};
use crate::montecarlo::{
    check_controller, check_count, check_normal_rows, draw_count, persistent_from, stream_normals,
    Controller, NoiseMode, RunOutcome, RunRange, RunTable,
};
use crate::needle3::Frame;
use crate::observation::Sensor;
use crate::params::{Parameters3, Uncertainty};
use crate::sim3::{Simulator3, Trajectory3};
use crate::state3::State3;
use rayon::prelude::*;

/// The reduced state x = (P_tip, ξ, L) and the control u = (δ, c1, c2).
pub const N_X3: usize = 7;
const N_U3: usize = 3;

/// The size of a 3-D observation: the tip (3), or the tip's and the target centre's images (6).
pub fn observation_size3(sensor: Sensor) -> usize {
    match sensor {
        Sensor::Tissue => 3,
        Sensor::World => 6,
    }
}

/// Everything one 3-D run draws, in the order its stream yields it: s_p (4 normals), the initial
/// tip-pose error (P 3, ξ 3), then per stage s_p again under [`NoiseMode::PerStage`] (after the
/// first stage), s_a (e_δ, e_κ1, e_κ2) and the stage's imaging noise (n_z).
#[derive(Debug, Clone, PartialEq)]
pub struct RunDraws3 {
    pub parameters: Vec<Parameters3>,
    /// Initial error of (P_tip, ξ); L is known exactly.
    pub initial: [f64; 6],
    pub imaging: Vec<Vec<f64>>,
}

/// How many standard normals one 3-D run consumes: 4 + 6 + T (3 + n_z), plus 4 (T − 1) per stage.
pub fn draw_size3(n_stages: usize, mode: NoiseMode, n_z: usize) -> usize {
    draw_count(n_stages, mode, 6, 3, n_z)
}

/// The standard normals of run `run` of the stream keyed by `seed` ([`draw_size3`] of them).
pub fn run_normals3(seed: u64, run: u64, n_stages: usize, mode: NoiseMode, n_z: usize) -> Vec<f64> {
    stream_normals(seed, run, draw_size3(n_stages, mode, n_z))
}

/// The draws a 3-D run makes from its standard normals (the map of `montecarlo::draws_from_normals`
/// with a second curvature error and a 3-D pose): each curvature error has σ_κ, each axis of ξ the
/// initial heading's σ.
pub fn draws_from_normals3(
    nominal: &Parameters3,
    uncertainty: &Uncertainty,
    normals: &[f64],
    n_stages: usize,
    mode: NoiseMode,
    n_z: usize,
) -> Result<RunDraws3> {
    let size = draw_size3(n_stages, mode, n_z);
    if normals.len() != size {
        return Err(invalid(
            "normals",
            format!(
                "expected {size} standard normals per run for {n_stages} stages, got {}",
                normals.len()
            ),
        ));
    }
    check_finite("normals", normals)?;
    let u = uncertainty;
    let mut xi = normals.iter().copied();
    let mut next = || xi.next().unwrap_or(0.0);
    let mut s_p = persistent_from(&nominal.common, u, &mut next);
    let mut initial = [0.0; 6];
    for (k, v) in initial.iter_mut().enumerate() {
        *v = if k < 3 {
            u.initial_position
        } else {
            u.initial_heading
        } * next();
    }
    let mut parameters = Vec::with_capacity(n_stages);
    let mut imaging = Vec::with_capacity(n_stages);
    for t in 0..n_stages {
        if mode == NoiseMode::PerStage && t > 0 {
            s_p = persistent_from(&nominal.common, u, &mut next);
        }
        let mut s = Parameters3 {
            common: s_p,
            curvature_error_2: 0.0,
        };
        s.common.insertion_error = u.sigma_insertion * next();
        s.common.curvature_error = u.sigma_curvature * next();
        s.curvature_error_2 = u.sigma_curvature * next();
        parameters.push(s);
        imaging.push((0..n_z).map(|_| u.imaging_noise * next()).collect());
    }
    Ok(RunDraws3 {
        parameters,
        initial,
        imaging,
    })
}

/// The draws of run `run` of the stream keyed by `seed`: the one source of a 3-D run's random
/// numbers, so that the Python contract's generic Monte Carlo reproduces the runs exactly.
pub fn draw_run3(
    nominal: &Parameters3,
    uncertainty: &Uncertainty,
    seed: u64,
    run: u64,
    n_stages: usize,
    mode: NoiseMode,
    n_z: usize,
) -> RunDraws3 {
    let normals = run_normals3(seed, run, n_stages, mode, n_z);
    match draws_from_normals3(nominal, uncertainty, &normals, n_stages, mode, n_z) {
        Ok(d) => d,
        Err(_) => unreachable!("run_normals3 yields draw_size3 finite normals"),
    }
}

/// A 3-D plan to validate and the controller that tracks it.
#[derive(Debug, Clone, Copy)]
pub struct ClosedLoopPlan3<'a> {
    /// y*_0.
    pub start: &'a State3,
    /// The frame of ξ's chart (`Simulator3::reduced`), the entry frame for the package's plans.
    pub chart: &'a Frame,
    pub x_nominal: &'a [[f64; N_X3]],
    pub z_nominal: &'a [Vec<f64>],
    pub controls: &'a [[f64; 3]],
    pub controller: &'a Controller,
    pub sensor: Sensor,
    /// Condensed tissue along the plan, or None for full steps (exact either way).
    pub band: Option<&'a Band<3>>,
}

impl Simulator3 {
    /// The noise-free observation of `sensor` (model §14): the tip in material coordinates
    /// (`tissue`), or the tip's and the target centre's images φ(P_tip), φ(c) (`world`).
    pub fn observe(&self, y: &State3, sensor: Sensor) -> Vec<f64> {
        match sensor {
            Sensor::Tissue => y.tip().pos.to_vec(),
            Sensor::World => {
                let u = &y.displacements[..];
                let c = self.material_point(self.config().target.center());
                let mut z = self.world(u, y.tip()).to_vec();
                z.extend(self.world(u, &c));
                z
            }
        }
    }
}

fn check_plan3(sim: &Simulator3, plan: &ClosedLoopPlan3<'_>) -> Result<()> {
    if let Some(b) = plan.band {
        b.check_simulator(sim)?;
    }
    let t_len = plan.controls.len();
    let p = plan.controller.p;
    if plan.x_nominal.len() != t_len + 1 || plan.z_nominal.len() != t_len + 1 {
        return Err(invalid(
            "plan",
            "nominal states and observations must have T+1 entries",
        ));
    }
    if p != observation_size3(plan.sensor) || plan.z_nominal.iter().any(|z| z.len() != p) {
        return Err(invalid(
            "controller",
            format!("observation size {p} does not match the sensor"),
        ));
    }
    check_finite("chart", plan.chart.as_slice())?;
    check_controller(plan.controller, t_len, N_U3, N_X3)?;
    sim.check_state(plan.start)
}

/// Row r of a row-major (rows, cols) block times v.
fn row_dot(m: &[f64], cols: usize, r: usize, v: &[f64]) -> f64 {
    m[r * cols..(r + 1) * cols]
        .iter()
        .zip(v)
        .map(|(a, b)| a * b)
        .sum()
}

/// One closed-loop run (model §8 in 3-D): u_t = clamp(u*_t + L_t x̂_t), a step, the noisy
/// observation and the Kalman update with the control the simulator applied.
fn run_closed_loop3(
    sim: &Simulator3,
    plan: &ClosedLoopPlan3<'_>,
    draws: &RunDraws3,
    keep: bool,
) -> Result<RunOutcome<N_X3>> {
    let (c, t_len) = (plan.controller, plan.controls.len());
    let (n, p) = (c.n, c.p);
    let nominal = sim.config().nominal;
    let mut x_start = plan.x_nominal[0];
    for (k, e) in draws.initial.iter().enumerate() {
        x_start[k] += e;
    }
    let solver = CondensedSolver::new(plan.band, sim, plan.start.displacements.clone())?;
    let mut tissue = Trajectory3::new(solver);
    // The start is perturbed in the run's tissue (s_p), without actuation error.
    let mut tissue_of_run = draws.parameters.first().copied().unwrap_or(nominal);
    tissue_of_run.common.insertion_error = 0.0;
    tissue_of_run.common.curvature_error = 0.0;
    tissue_of_run.curvature_error_2 = 0.0;
    let mut y = sim.with_reduced_in(plan.start, x_start, plan.chart, &tissue_of_run, &mut tissue)?;
    let mut xhat = vec![0.0; n];
    let mut trajectory = keep.then(|| vec![sim.reduced(&y, plan.chart)]);
    for t in 0..t_len {
        let l = &c.l[t * N_U3 * n..(t + 1) * N_U3 * n];
        let mut u = plan.controls[t];
        for (r, v) in u.iter_mut().enumerate() {
            *v += row_dot(l, n, r, &xhat);
        }
        if u.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::Numerical(format!(
                "monte_carlo: the feedback control of stage {} is not finite (controller gains overflow)",
                t + 1
            )));
        }
        let (next, info) = sim.step_in(&y, u, &draws.parameters[t], &mut tissue)?;
        y = next;
        let du: Vec<f64> = (0..N_U3).map(|k| info.control[k] - plan.controls[t][k]).collect();
        let a = &c.a[t * n * n..(t + 1) * n * n];
        let b = &c.b[t * n * N_U3..(t + 1) * n * N_U3];
        let prior: Vec<f64> = (0..n)
            .map(|r| row_dot(a, n, r, &xhat) + row_dot(b, N_U3, r, &du))
            .collect();
        let z = sim.observe(&y, plan.sensor);
        let h = &c.h[(t + 1) * p * n..(t + 2) * p * n];
        let innovation: Vec<f64> = (0..p)
            .map(|r| z[r] + draws.imaging[t][r] - plan.z_nominal[t + 1][r] - row_dot(h, n, r, &prior))
            .collect();
        let k = &c.k[t * n * p..(t + 1) * n * p];
        for r in 0..n {
            xhat[r] = prior[r] + row_dot(k, p, r, &innovation);
        }
        if let Some(tr) = trajectory.as_mut() {
            tr.push(sim.reduced(&y, plan.chart));
        }
    }
    let x = sim.reduced(&y, plan.chart);
    if xhat.iter().chain(&x).any(|v| !v.is_finite()) {
        return Err(CoreError::Numerical(
            "monte_carlo: the final state or its estimate is not finite (controller gains overflow)".into(),
        ));
    }
    let xt = plan.x_nominal[t_len];
    Ok(RunOutcome {
        outcome: sim.outcome(&y),
        final_deviation: std::array::from_fn(|k| x[k] - xt[k]),
        trajectory,
        fell_back: tissue.fell_back(),
    })
}

/// Runs closed-loop executions of a 3-D plan, drawing from `uncertainty`.
pub fn monte_carlo3(
    sim: &Simulator3,
    plan: &ClosedLoopPlan3<'_>,
    uncertainty: &Uncertainty,
    mode: NoiseMode,
    runs: &RunRange,
) -> Result<RunTable<N_X3>> {
    check_plan3(sim, plan)?;
    check_count(runs.count)?;
    let (t_len, p) = (plan.controls.len(), plan.controller.p);
    let nominal = sim.config().nominal;
    let outcomes = (0..runs.count as u64)
        .into_par_iter()
        .map(|i| {
            let run = runs.first + i;
            let draws = draw_run3(&nominal, uncertainty, runs.seed, run, t_len, mode, p);
            run_closed_loop3(sim, plan, &draws, run < runs.keep_trajectories)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(RunTable::from_runs(outcomes))
}

/// The runs of [`monte_carlo3`] driven by chosen standard normals, a row of [`draw_size3`] per
/// run: row i gives the run `monte_carlo3` makes from a stream whose normals are that row (the
/// runs of importance sampling and control variates). Keeps the trajectories of the first
/// `keep_trajectories` rows.
pub fn monte_carlo3_on_normals(
    sim: &Simulator3,
    plan: &ClosedLoopPlan3<'_>,
    uncertainty: &Uncertainty,
    mode: NoiseMode,
    normals: &[f64],
    keep_trajectories: usize,
) -> Result<RunTable<N_X3>> {
    check_plan3(sim, plan)?;
    let (t_len, p) = (plan.controls.len(), plan.controller.p);
    let size = draw_size3(t_len, mode, p);
    check_normal_rows(normals, size, t_len, p)?;
    let nominal = sim.config().nominal;
    let outcomes = normals
        .par_chunks(size)
        .enumerate()
        .map(|(i, xi)| {
            let draws = draws_from_normals3(&nominal, uncertainty, xi, t_len, mode, p)?;
            run_closed_loop3(sim, plan, &draws, i < keep_trajectories)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(RunTable::from_runs(outcomes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim3::tests::{nominal, simulator_with};
    use crate::tet::Vec3;

    /// A feedback controller on the tip alone: u gains pulling the tip back, a filter trusting the
    /// tissue sensor fully (K = [I; 0], H = [I 0]), A = I, B = 0.
    fn controller(t_len: usize) -> Controller {
        let (n, p) = (N_X3, 3);
        let mut l = vec![0.0; t_len * N_U3 * n];
        let mut k = vec![0.0; t_len * n * p];
        let mut a = vec![0.0; t_len * n * n];
        let mut h = vec![0.0; (t_len + 1) * p * n];
        for t in 0..t_len {
            l[t * N_U3 * n + n + 1] = -0.05; // c1 against y
            l[t * N_U3 * n + 2 * n + 2] = -0.05; // c2 against z
            for r in 0..3 {
                k[t * n * p + r * p + r] = 1.0;
            }
            for r in 0..n {
                a[t * n * n + r * n + r] = 1.0;
            }
        }
        for t in 0..=t_len {
            for r in 0..3 {
                h[t * p * n + r * n + r] = 1.0;
            }
        }
        Controller {
            n,
            p,
            l,
            k,
            a,
            b: vec![0.0; t_len * n * N_U3],
            h,
        }
    }

    /// `f` on a plan of six stages in tissue rigid or deforming, on a band or with full steps.
    fn with_plan<R>(rigid: bool, band: bool, f: impl FnOnce(&Simulator3, &ClosedLoopPlan3<'_>) -> R) -> R {
        let sim = simulator_with(rigid, 10.0, vec![]);
        let controls = [[5.0, 0.4, 0.2]; 6];
        let y0 = sim.initial_state();
        let (states, _) = sim.rollout(&y0, &controls, &[nominal()]).unwrap();
        let chart = y0.frame;
        let x: Vec<[f64; N_X3]> = states.iter().map(|y| sim.reduced(y, &chart)).collect();
        let z: Vec<Vec<f64>> = states.iter().map(|y| sim.observe(y, Sensor::Tissue)).collect();
        let path: Vec<Vec3> = states[6].shaft.iter().map(|p| p.pos).collect();
        let band = band.then(|| Band::new(&sim, &path, &[], 6.0, nominal().common.poisson_ratio).unwrap());
        let c = controller(controls.len());
        let plan = ClosedLoopPlan3 {
            start: &y0,
            chart: &chart,
            x_nominal: &x,
            z_nominal: &z,
            controls: &controls,
            controller: &c,
            sensor: Sensor::Tissue,
            band: band.as_ref(),
        };
        f(&sim, &plan)
    }

    const RUNS: RunRange = RunRange {
        seed: 7,
        first: 3,
        count: 12,
        keep_trajectories: 5,
    };

    fn run_table(rigid: bool, band: bool, threads: usize) -> RunTable<N_X3> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        with_plan(rigid, band, |sim, plan| {
            pool.install(|| monte_carlo3(sim, plan, &Uncertainty::default(), NoiseMode::Persistent, &RUNS))
                .unwrap()
        })
    }

    #[test]
    fn runs_on_the_streams_normals_are_the_streams_runs() {
        with_plan(false, true, |sim, plan| {
            let (u, mode) = (Uncertainty::default(), NoiseMode::PerStage);
            let streams = monte_carlo3(sim, plan, &u, mode, &RUNS).unwrap();
            let first = RUNS.first;
            let normals: Vec<f64> = (first..first + RUNS.count as u64)
                .flat_map(|r| run_normals3(RUNS.seed, r, 6, mode, 3))
                .collect();
            // Runs 3 and 4 keep their trajectories (below 5): rows 0 and 1.
            let rows = monte_carlo3_on_normals(sim, plan, &u, mode, &normals, 2).unwrap();
            assert_eq!(rows, streams);
            assert_ne!(
                rows.final_deviation[0], rows.final_deviation[1],
                "the draws moved no run"
            );
            assert!(monte_carlo3_on_normals(sim, plan, &u, mode, &normals[1..], 0).is_err());
        })
    }

    #[test]
    fn runs_are_the_same_at_any_thread_count_and_condensed_equals_full() {
        let one = run_table(false, false, 1);
        assert_eq!(one, run_table(false, false, 2));
        let condensed = run_table(false, true, 2);
        assert_eq!(condensed.success, one.success);
        assert!(condensed.fell_back.iter().all(|f| !f));
        for (a, b) in one.final_deviation.iter().zip(&condensed.final_deviation) {
            for k in 0..N_X3 {
                assert!((a[k] - b[k]).abs() < 1e-9, "{a:?} vs {b:?}");
            }
        }
        // Runs 3..15 kept below index 5: runs 3 and 4.
        assert_eq!(one.trajectories.len(), 2);
        assert_eq!(one.trajectories[0].len(), 7);
    }

    #[test]
    fn a_run_without_noise_follows_the_plan_and_noise_moves_it() {
        let table = run_table(true, false, 2);
        let spread = table
            .final_deviation
            .iter()
            .map(|d| d[1].abs())
            .fold(0.0, f64::max);
        assert!(spread > 0.01, "the draws moved no run: {spread}");
        let zero = Uncertainty::from_array([0.0; 9]).unwrap();
        let d = draws_from_normals3(
            &nominal(),
            &zero,
            &run_normals3(1, 0, 4, NoiseMode::PerStage, 3),
            4,
            NoiseMode::PerStage,
            3,
        )
        .unwrap();
        assert!(d.initial.iter().all(|v| *v == 0.0));
        assert!(d
            .parameters
            .iter()
            .all(|s| s.curvature_error_2 == 0.0 && s.common.insertion_error == 0.0));
        assert_eq!(
            run_normals3(1, 0, 4, NoiseMode::PerStage, 3).len(),
            draw_size3(4, NoiseMode::PerStage, 3)
        );
        assert!(draws_from_normals3(&nominal(), &zero, &[0.0; 3], 4, NoiseMode::PerStage, 3).is_err());
    }
}
