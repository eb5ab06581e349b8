//! Closed-loop Monte-Carlo validation of a plan and its LQG controller in the full simulator
//! (model §8). Runs are independent ChaCha streams keyed by (seed, run index), in parallel with
//! rayon; each run is deterministic, so results do not depend on the thread count.

use crate::condensed::{Band, CondensedSolver};
use crate::error::{check_finite, invalid, CoreError, Result};
use crate::observation::Sensor;
use crate::params::{Parameters, Uncertainty};
use crate::sim::{Simulator, Trajectory};
use crate::state::{Outcome, State};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

/// How the persistent parameters are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseMode {
    /// Once per run (the physical model).
    Persistent,
    /// Anew every stage (the published model).
    PerStage,
}

impl NoiseMode {
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "persistent" => Ok(NoiseMode::Persistent),
            "per_stage" => Ok(NoiseMode::PerStage),
            other => Err(invalid(
                "mode",
                format!("expected 'persistent' or 'per_stage', got {other:?}"),
            )),
        }
    }
}

/// The time-varying LQG controller and the linear model its Kalman filter uses, row-major:
/// L (T, m, n), K (T, n, p), A (T, n, n), B (T, n, m), H (T+1, p, n); n = 4, or 8 when the state
/// is augmented with s_p.
#[derive(Debug, Clone, PartialEq)]
pub struct Controller {
    pub n: usize,
    pub p: usize,
    pub l: Vec<f64>,
    pub k: Vec<f64>,
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    pub h: Vec<f64>,
}

/// The plan to validate and the controller that tracks it.
#[derive(Debug, Clone, Copy)]
pub struct ClosedLoopPlan<'a> {
    /// y*_0, the full state the plan starts from.
    pub start: &'a State,
    /// x*_0 … x*_T.
    pub x_nominal: &'a [[f64; 4]],
    /// z*_0 … z*_T, noise-free observations along the plan.
    pub z_nominal: &'a [Vec<f64>],
    /// u*_0 … u*_{T−1}.
    pub controls: &'a [[f64; 2]],
    pub controller: &'a Controller,
    pub sensor: Sensor,
    /// Condensed tissue along the plan (model §11), or None for full steps. Runs whose ν differs
    /// from the band's, or whose tip strays out of it, continue with full steps.
    pub band: Option<&'a Band>,
}

/// Which runs of the stream keyed by `seed` to execute: `first .. first + count`, keeping the
/// trajectories of runs with an index below `keep_trajectories` (absolute, so that splitting an
/// evaluation into chunks keeps the same runs' trajectories).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunRange {
    pub seed: u64,
    pub first: u64,
    pub count: usize,
    pub keep_trajectories: u64,
}

/// One run's outcome; N the reduced state's size (4 in 2-D, 7 in 3-D).
#[derive(Debug, Clone, PartialEq)]
pub struct RunOutcome<const N: usize = 4> {
    pub outcome: Outcome,
    /// x_T − x*_T.
    pub final_deviation: [f64; N],
    /// The reduced states x_0 … x_T, when kept.
    pub trajectory: Option<Vec<[f64; N]>>,
    /// The run left the band and finished with full steps.
    pub fell_back: bool,
}

/// The outcomes of a range of runs, a column each (what the bindings hand to numpy).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunTable<const N: usize = 4> {
    pub success: Vec<bool>,
    pub collided: Vec<bool>,
    pub exited: Vec<bool>,
    pub in_target: Vec<bool>,
    /// Obstacle and stage of the first collision, −1 without one.
    pub collision_obstacle: Vec<i64>,
    pub collision_stage: Vec<i64>,
    pub final_deviation: Vec<[f64; N]>,
    /// The kept trajectories, in run order.
    pub trajectories: Vec<Vec<[f64; N]>>,
    /// Runs that left the condensed band and finished with full steps.
    pub fell_back: Vec<bool>,
}

impl<const N: usize> RunTable<N> {
    pub(crate) fn from_runs(runs: Vec<RunOutcome<N>>) -> Self {
        let mut t = RunTable::default();
        for r in runs {
            let o = r.outcome;
            t.success.push(o.success());
            t.collided.push(o.collided);
            t.exited.push(o.exited);
            t.in_target.push(o.in_target);
            t.collision_obstacle.push(o.collision.map_or(-1, |c| c.0 as i64));
            t.collision_stage.push(o.collision.map_or(-1, |c| c.1 as i64));
            t.final_deviation.push(r.final_deviation);
            t.trajectories.extend(r.trajectory);
            t.fell_back.push(r.fell_back);
        }
        t
    }
}

const N_U: usize = 2;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// s_p from four standard normals (ln E, ν, ln μ_f, ln F_c), in that order.
pub(crate) fn persistent_from(
    nominal: &Parameters,
    u: &Uncertainty,
    next: &mut impl FnMut() -> f64,
) -> Parameters {
    let mut s = *nominal;
    s.youngs_modulus *= (u.log_sigma_youngs_modulus * next()).exp();
    // ν stays inside the admissible range however wide its spread.
    s.poisson_ratio = (s.poisson_ratio + u.sigma_poisson_ratio * next()).clamp(-0.99, 0.499);
    s.friction *= (u.log_sigma_friction * next()).exp();
    s.cutting_force *= (u.log_sigma_cutting_force * next()).exp();
    s
}

/// Everything one run draws, in the order its ChaCha stream yields it: s_p (4 normals), the
/// initial tip-pose error (3), then per stage s_p again under [`NoiseMode::PerStage`] (after the
/// first stage), s_a (2) and the imaging noise of the stage's observation (n_z).
#[derive(Debug, Clone, PartialEq)]
pub struct RunDraws {
    /// The parameter values of stage t = 1 … T (index t − 1), s_a included.
    pub parameters: Vec<Parameters>,
    /// Initial tip-pose error (x, y, Θ); L is known exactly.
    pub initial: [f64; 3],
    /// Imaging noise added to the observation after stage t = 1 … T (index t − 1), n_z each.
    pub imaging: Vec<Vec<f64>>,
}

/// How many standard normals one run consumes (the layout of [`RunDraws`]):
/// 4 + 3 + T (2 + n_z), plus 4 (T − 1) under [`NoiseMode::PerStage`].
pub fn draw_size(n_stages: usize, mode: NoiseMode, n_z: usize) -> usize {
    draw_count(n_stages, mode, 3, 2, n_z)
}

/// The normals of a run's layout: s_p (4), the initial pose error (`n_pose`), per stage the actuation
/// errors (`n_actuation`) and the imaging noise (`n_z`), and s_p again per stage after the first
/// under [`NoiseMode::PerStage`].
pub(crate) fn draw_count(
    n_stages: usize,
    mode: NoiseMode,
    n_pose: usize,
    n_actuation: usize,
    n_z: usize,
) -> usize {
    let redraws = match mode {
        NoiseMode::PerStage => 4 * n_stages.saturating_sub(1),
        NoiseMode::Persistent => 0,
    };
    4 + n_pose + n_stages * (n_actuation + n_z) + redraws
}

/// The standard normals of run `run` of the stream keyed by `seed`, in the order
/// [`draws_from_normals`] reads them ([`draw_size`] of them).
pub fn run_normals(seed: u64, run: u64, n_stages: usize, mode: NoiseMode, n_z: usize) -> Vec<f64> {
    stream_normals(seed, run, draw_size(n_stages, mode, n_z))
}

/// The first `count` standard normals of stream `run` of the ChaCha generator keyed by `seed`.
pub(crate) fn stream_normals(seed: u64, run: u64, count: usize) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(run);
    (0..count).map(|_| normal(&mut rng)).collect()
}

/// The normals of runs `first .. first + count` of the stream keyed by `seed`, row after row
/// (each [`run_normals`]), in parallel; the same at any thread count.
pub fn normals_of_runs(
    seed: u64,
    first: u64,
    count: usize,
    n_stages: usize,
    mode: NoiseMode,
    n_z: usize,
) -> Vec<f64> {
    (0..count as u64)
        .into_par_iter()
        .flat_map_iter(|i| run_normals(seed, first + i, n_stages, mode, n_z))
        .collect()
}

/// The draws a run makes from its standard normals ξ (model §8): s_p = s*_p scaled by
/// exp(σ ξ) (ν shifted by σ_ν ξ and kept admissible), the initial error and s_a and the imaging
/// noise σ ξ. `normals` holds [`draw_size`] values; the one map from normals to a run, so that
/// runs driven by chosen normals (importance sampling) are runs of the same model.
pub fn draws_from_normals(
    nominal: &Parameters,
    uncertainty: &Uncertainty,
    normals: &[f64],
    n_stages: usize,
    mode: NoiseMode,
    n_z: usize,
) -> Result<RunDraws> {
    let size = draw_size(n_stages, mode, n_z);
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
    let mut xi = normals.iter().copied();
    let mut next = || xi.next().unwrap_or(0.0);
    let mut s_p = persistent_from(nominal, uncertainty, &mut next);
    let initial = [
        uncertainty.initial_position * next(),
        uncertainty.initial_position * next(),
        uncertainty.initial_heading * next(),
    ];
    let mut parameters = Vec::with_capacity(n_stages);
    let mut imaging = Vec::with_capacity(n_stages);
    for t in 0..n_stages {
        if mode == NoiseMode::PerStage && t > 0 {
            s_p = persistent_from(nominal, uncertainty, &mut next);
        }
        let mut s = s_p;
        s.insertion_error = uncertainty.sigma_insertion * next();
        s.curvature_error = uncertainty.sigma_curvature * next();
        parameters.push(s);
        imaging.push((0..n_z).map(|_| uncertainty.imaging_noise * next()).collect());
    }
    Ok(RunDraws {
        parameters,
        initial,
        imaging,
    })
}

/// The draws of run `run` of the stream keyed by `seed` (model §8): the one source of every
/// random number a Monte-Carlo run uses, so that another executor of the same plan (the Python
/// contract's generic Monte Carlo) reproduces the runs exactly.
pub fn draw_run(
    nominal: &Parameters,
    uncertainty: &Uncertainty,
    seed: u64,
    run: u64,
    n_stages: usize,
    mode: NoiseMode,
    n_z: usize,
) -> RunDraws {
    let normals = run_normals(seed, run, n_stages, mode, n_z);
    match draws_from_normals(nominal, uncertainty, &normals, n_stages, mode, n_z) {
        Ok(d) => d,
        // The stream yields draw_size finite normals, so the map cannot refuse them.
        Err(_) => unreachable!("run_normals yields draw_size finite normals"),
    }
}

/// Most runs one call takes (their outcomes are held in memory together).
pub const MAX_RUNS_PER_CALL: usize = 1 << 20;

/// Checks a closed-loop plan against `sim` (sizes, finite gains, the band, the start).
fn check_plan(sim: &Simulator, plan: &ClosedLoopPlan<'_>) -> Result<()> {
    let ClosedLoopPlan {
        start,
        x_nominal,
        z_nominal,
        controls,
        controller,
        sensor,
        band,
    } = *plan;
    if let Some(b) = band {
        b.check_simulator(sim)?;
    }
    let t_len = controls.len();
    let p = controller.p;
    if x_nominal.len() != t_len + 1 || z_nominal.len() != t_len + 1 {
        return Err(invalid(
            "plan",
            "nominal states and observations must have T+1 entries",
        ));
    }
    if p != sensor.dimension() || z_nominal.iter().any(|z| z.len() != p) {
        return Err(invalid(
            "controller",
            format!("observation size {p} does not match the sensor"),
        ));
    }
    check_controller(controller, t_len, N_U, 4)?;
    sim.check_state(start)
}

/// The controller's arrays fit T = `t_len` stages, `n_u` controls and a state of at least `n_x`
/// (the reduced state, more when augmented), and are finite.
pub(crate) fn check_controller(controller: &Controller, t_len: usize, n_u: usize, n_x: usize) -> Result<()> {
    let (n, p) = (controller.n, controller.p);
    let sizes = [
        (&controller.l, t_len * n_u * n, "L"),
        (&controller.k, t_len * n * p, "K"),
        (&controller.a, t_len * n * n, "A"),
        (&controller.b, t_len * n * n_u, "B"),
        (&controller.h, (t_len + 1) * p * n, "H"),
    ];
    for (v, len, name) in sizes {
        if v.len() != len {
            return Err(invalid(
                format!("controller.{name}"),
                format!(
                    "expected {len} values for {t_len} stages and state size {n}, got {}",
                    v.len()
                ),
            ));
        }
        check_finite(&format!("controller.{name}"), v)?;
    }
    if n < n_x {
        return Err(invalid(
            "controller",
            format!("state size {n} is smaller than the reduced state ({n_x})"),
        ));
    }
    Ok(())
}

pub(crate) fn check_count(count: usize) -> Result<()> {
    if count > MAX_RUNS_PER_CALL {
        return Err(invalid(
            "n_runs",
            format!("{count} runs in one call, more than {MAX_RUNS_PER_CALL} (call in chunks)"),
        ));
    }
    Ok(())
}

/// One closed-loop run of `plan` under `draws` (model §8): u_t = clamp(u*_t + L_t x̂_t), a
/// simulator step, the noisy observation and the Kalman update on the deviation.
fn run_closed_loop(
    sim: &Simulator,
    plan: &ClosedLoopPlan<'_>,
    draws: &RunDraws,
    keep: bool,
) -> Result<RunOutcome> {
    let ClosedLoopPlan {
        start,
        x_nominal,
        z_nominal,
        controls,
        controller,
        sensor,
        band,
    } = *plan;
    let nominal = sim.config().nominal;
    let t_len = controls.len();
    let (n, p) = (controller.n, controller.p);
    // Initial tip-pose error.
    let x0 = x_nominal[0];
    let x_start = [
        x0[0] + draws.initial[0],
        x0[1] + draws.initial[1],
        x0[2] + draws.initial[2],
        x0[3],
    ];
    let mut tissue = Trajectory::new(CondensedSolver::new(band, sim, start.displacements.clone())?);
    // The start is perturbed in the run's tissue (s_p), without actuation error.
    let mut tissue_of_run = draws.parameters.first().copied().unwrap_or(nominal);
    tissue_of_run.insertion_error = nominal.insertion_error;
    tissue_of_run.curvature_error = nominal.curvature_error;
    let mut y = sim.with_reduced_in(start, x_start, &tissue_of_run, &mut tissue)?;
    let mut xhat = vec![0.0; n];
    let mut trajectory = keep.then(|| vec![sim.reduced(&y)]);
    for t in 0..t_len {
        let s = draws.parameters[t];
        // ū_t = L_t x̂_t, clamped as the simulator clamps it.
        let l = &controller.l[t * N_U * n..(t + 1) * N_U * n];
        let mut u = controls[t];
        for r in 0..N_U {
            u[r] += (0..n).map(|c| l[r * n + c] * xhat[c]).sum::<f64>();
        }
        if !(u[0].is_finite() && u[1].is_finite()) {
            return Err(CoreError::Numerical(format!(
                "monte_carlo: the feedback control of stage {} is not finite (controller gains overflow)",
                t + 1
            )));
        }
        let (next, info) = sim.step_in(&y, u, &s, &mut tissue)?;
        y = next;
        let du = [info.control[0] - controls[t][0], info.control[1] - controls[t][1]];
        // Kalman filter on the deviation: predict with the applied control, update with
        // the noisy observation.
        let a = &controller.a[t * n * n..(t + 1) * n * n];
        let b = &controller.b[t * n * N_U..(t + 1) * n * N_U];
        let prior: Vec<f64> = (0..n)
            .map(|r| {
                (0..n).map(|c| a[r * n + c] * xhat[c]).sum::<f64>()
                    + b[r * N_U] * du[0]
                    + b[r * N_U + 1] * du[1]
            })
            .collect();
        let z = sim.observe(&y, sensor);
        let h = &controller.h[(t + 1) * p * n..(t + 2) * p * n];
        let innovation: Vec<f64> = (0..p)
            .map(|r| {
                z[r] + draws.imaging[t][r]
                    - z_nominal[t + 1][r]
                    - (0..n).map(|c| h[r * n + c] * prior[c]).sum::<f64>()
            })
            .collect();
        let k = &controller.k[t * n * p..(t + 1) * n * p];
        for r in 0..n {
            xhat[r] = prior[r] + (0..p).map(|c| k[r * p + c] * innovation[c]).sum::<f64>();
        }
        if let Some(tr) = trajectory.as_mut() {
            tr.push(sim.reduced(&y));
        }
    }
    let x = sim.reduced(&y);
    if xhat.iter().chain(&x).any(|v| !v.is_finite()) {
        return Err(CoreError::Numerical(
            "monte_carlo: the final state or its estimate is not finite (controller gains overflow)".into(),
        ));
    }
    let xt = x_nominal[t_len];
    Ok(RunOutcome {
        outcome: sim.outcome(&y),
        final_deviation: [x[0] - xt[0], x[1] - xt[1], x[2] - xt[2], x[3] - xt[3]],
        trajectory,
        fell_back: tissue.fell_back(),
    })
}

/// Runs closed-loop executions of `plan` in `sim`, drawing from the scene's uncertainty model.
pub fn monte_carlo(
    sim: &Simulator,
    plan: &ClosedLoopPlan<'_>,
    mode: NoiseMode,
    runs: &RunRange,
) -> Result<RunTable> {
    check_plan(sim, plan)?;
    check_count(runs.count)?;
    let config = sim.config();
    let (t_len, p) = (plan.controls.len(), plan.controller.p);
    let outcomes = (0..runs.count as u64)
        .into_par_iter()
        .map(|i| {
            let run = runs.first + i;
            let draws = draw_run(
                &config.nominal,
                &config.uncertainty,
                runs.seed,
                run,
                t_len,
                mode,
                p,
            );
            run_closed_loop(sim, plan, &draws, run < runs.keep_trajectories)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(RunTable::from_runs(outcomes))
}

/// Runs closed-loop executions of `plan` in `sim` on chosen standard normals: `normals` holds
/// one row of [`draw_size`] values per run, mapped by [`draws_from_normals`] (the map
/// [`draw_run`] applies to its stream), so that run i equals [`monte_carlo`]'s run of the stream
/// whose normals are row i ([`run_normals`]). Importance sampling and control variates choose the
/// rows. Keeps the trajectories of the first `keep_trajectories` rows.
pub fn monte_carlo_on_normals(
    sim: &Simulator,
    plan: &ClosedLoopPlan<'_>,
    mode: NoiseMode,
    normals: &[f64],
    keep_trajectories: usize,
) -> Result<RunTable> {
    check_plan(sim, plan)?;
    let config = sim.config();
    let (t_len, p) = (plan.controls.len(), plan.controller.p);
    let size = draw_size(t_len, mode, p);
    check_normal_rows(normals, size, t_len, p)?;
    let outcomes = normals
        .par_chunks(size)
        .enumerate()
        .map(|(i, xi)| {
            let draws = draws_from_normals(&config.nominal, &config.uncertainty, xi, t_len, mode, p)?;
            run_closed_loop(sim, plan, &draws, i < keep_trajectories)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(RunTable::from_runs(outcomes))
}

/// Chosen normals as whole rows of `size` (one run each, T = `t_len`, n_z = `p`), a run count
/// [`check_count`] allows.
pub(crate) fn check_normal_rows(normals: &[f64], size: usize, t_len: usize, p: usize) -> Result<()> {
    if !normals.len().is_multiple_of(size) {
        return Err(invalid(
            "normals",
            format!(
                "expected rows of {size} standard normals (T = {t_len}, n_z = {p}), got {} values",
                normals.len()
            ),
        ));
    }
    check_count(normals.len() / size)
}
