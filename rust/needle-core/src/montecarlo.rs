//! Closed-loop Monte-Carlo validation of a plan and its LQG controller in the full simulator
//! (DESIGN §8). Runs are independent ChaCha streams keyed by (seed, run index), in parallel with
//! rayon; each run is deterministic, so results do not depend on the thread count.

use crate::error::{check_finite, invalid, Result};
use crate::sim::{Parameters, Simulator, State};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

/// Standard deviations of the uncertainty model (DESIGN §3); log-spreads for E, μ_f, F_c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncertainty {
    pub log_sigma_youngs_modulus: f64,
    pub sigma_poisson_ratio: f64,
    pub log_sigma_friction: f64,
    pub log_sigma_cutting_force: f64,
    pub sigma_insertion: f64,
    pub sigma_curvature: f64,
    pub imaging_noise: f64,
    pub initial_position: f64,
    pub initial_heading: f64,
}

/// How the persistent parameters are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseMode {
    /// Once per run (the physical model).
    Persistent,
    /// Anew every stage (the published model).
    PerStage,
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

/// One run's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOutcome {
    pub success: bool,
    pub collided: bool,
    /// (obstacle, stage) of the first collision.
    pub collision: Option<(usize, usize)>,
    pub exited: bool,
    /// The final tip lies in the target.
    pub in_target: bool,
    /// x_T − x*_T.
    pub final_deviation: [f64; 4],
    /// The reduced states x_0 … x_T, when kept.
    pub trajectory: Option<Vec<[f64; 4]>>,
}

const N_U: usize = 2;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

fn draw_persistent(nominal: &Parameters, u: &Uncertainty, rng: &mut ChaCha8Rng) -> Parameters {
    let mut s = *nominal;
    s.youngs_modulus *= (u.log_sigma_youngs_modulus * normal(rng)).exp();
    // ν stays inside the admissible range however wide its spread.
    s.poisson_ratio = (s.poisson_ratio + u.sigma_poisson_ratio * normal(rng)).clamp(-0.99, 0.499);
    s.friction *= (u.log_sigma_friction * normal(rng)).exp();
    s.cutting_force *= (u.log_sigma_cutting_force * normal(rng)).exp();
    s
}

/// Runs `n_runs` closed-loop executions, runs `first_run .. first_run + n_runs` of the stream
/// keyed by `seed` (so a long evaluation can be split into chunks with identical results).
#[allow(clippy::too_many_arguments)]
pub fn monte_carlo(
    sim: &Simulator,
    start: &State,
    x_nominal: &[[f64; 4]],
    z_nominal: &[Vec<f64>],
    controls: &[[f64; 2]],
    controller: &Controller,
    uncertainty: &Uncertainty,
    mode: NoiseMode,
    world_sensor: bool,
    seed: u64,
    first_run: u64,
    n_runs: usize,
    keep_trajectories: usize,
) -> Result<Vec<RunOutcome>> {
    let t_len = controls.len();
    let (n, p) = (controller.n, controller.p);
    if x_nominal.len() != t_len + 1 || z_nominal.len() != t_len + 1 {
        return Err(invalid("plan", "nominal states and observations must have T+1 entries"));
    }
    if p != if world_sensor { 4 } else { 2 } || z_nominal.iter().any(|z| z.len() != p) {
        return Err(invalid("controller", format!("observation size {p} does not match the sensor")));
    }
    let sizes = [(&controller.l, t_len * N_U * n, "L"), (&controller.k, t_len * n * p, "K"), (&controller.a, t_len * n * n, "A"), (&controller.b, t_len * n * N_U, "B"), (&controller.h, (t_len + 1) * p * n, "H")];
    for (v, len, name) in sizes {
        if v.len() != len {
            return Err(invalid(format!("controller.{name}"), format!("expected {len} values for {t_len} stages and state size {n}, got {}", v.len())));
        }
        check_finite(&format!("controller.{name}"), v)?;
    }
    if n < 4 {
        return Err(invalid("controller", format!("state size {n} is smaller than the reduced state (4)")));
    }
    sim.check_state(start)?;
    let nominal = sim.config().nominal;
    (0..n_runs as u64)
        .into_par_iter()
        .map(|i| {
            let run = first_run + i;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(run);
            let mut s_p = draw_persistent(&nominal, uncertainty, &mut rng);
            // Initial tip-pose error.
            let x0 = x_nominal[0];
            let x_start = [
                x0[0] + uncertainty.initial_position * normal(&mut rng),
                x0[1] + uncertainty.initial_position * normal(&mut rng),
                x0[2] + uncertainty.initial_heading * normal(&mut rng),
                x0[3],
            ];
            let mut y = sim.with_reduced_at(start, x_start, &s_p)?;
            let mut xhat = vec![0.0; n];
            let keep = (run as usize) < keep_trajectories;
            let mut trajectory = keep.then(|| vec![sim.reduced(&y)]);
            for t in 0..t_len {
                if mode == NoiseMode::PerStage && t > 0 {
                    s_p = draw_persistent(&nominal, uncertainty, &mut rng);
                }
                let mut s = s_p;
                s.insertion_error = uncertainty.sigma_insertion * normal(&mut rng);
                s.curvature_error = uncertainty.sigma_curvature * normal(&mut rng);
                // ū_t = L_t x̂_t, clamped as the simulator clamps it.
                let l = &controller.l[t * N_U * n..(t + 1) * N_U * n];
                let mut u = controls[t];
                for r in 0..N_U {
                    u[r] += (0..n).map(|c| l[r * n + c] * xhat[c]).sum::<f64>();
                }
                let (next, info) = sim.step(&y, u, &s)?;
                y = next;
                let du = [info.control[0] - controls[t][0], info.control[1] - controls[t][1]];
                // Kalman filter on the deviation: predict with the applied control, update with
                // the noisy observation.
                let a = &controller.a[t * n * n..(t + 1) * n * n];
                let b = &controller.b[t * n * N_U..(t + 1) * n * N_U];
                let prior: Vec<f64> = (0..n).map(|r| (0..n).map(|c| a[r * n + c] * xhat[c]).sum::<f64>() + b[r * N_U] * du[0] + b[r * N_U + 1] * du[1]).collect();
                let z = sim.observe(&y, world_sensor);
                let h = &controller.h[(t + 1) * p * n..(t + 2) * p * n];
                let innovation: Vec<f64> = (0..p)
                    .map(|r| z[r] + uncertainty.imaging_noise * normal(&mut rng) - z_nominal[t + 1][r] - (0..n).map(|c| h[r * n + c] * prior[c]).sum::<f64>())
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
            let xt = x_nominal[t_len];
            let in_target = sim.config().target.contains([x[0], x[1]]);
            Ok(RunOutcome {
                success: in_target && !y.collided && !y.exited,
                collided: y.collided,
                collision: y.collision,
                exited: y.exited,
                in_target,
                final_deviation: [x[0] - xt[0], x[1] - xt[1], x[2] - xt[2], x[3] - xt[3]],
                trajectory,
            })
        })
        .collect()
}
