//! Closed-loop Monte Carlo (model §8): the same runs whatever the thread count, and a range of
//! runs equal to its runs taken one at a time.

mod common;

use common::prototype_scene;
use needle_core::montecarlo::{
    draw_run, draw_size, draws_from_normals, monte_carlo, monte_carlo_on_normals, normals_of_runs,
    run_normals, ClosedLoopPlan, Controller, NoiseMode, RunRange, RunTable,
};
use needle_core::observation::Sensor;
use needle_core::{Simulator, Uncertainty};

const T: usize = 40;

/// A straight plan to the target with a small tracking controller on the tissue sensor.
fn run(sim: &Simulator, runs: &RunRange) -> RunTable {
    with_plan(sim, |plan| {
        monte_carlo(sim, plan, NoiseMode::Persistent, runs).unwrap()
    })
}

/// `f` on the straight plan of [`run`] and its controller.
fn with_plan<R>(sim: &Simulator, f: impl FnOnce(&ClosedLoopPlan<'_>) -> R) -> R {
    let s = sim.config().nominal;
    let start = sim.initial_state();
    let controls = vec![[2.0, 0.0]; T];
    let (states, _) = sim.rollout(&start, &controls, &[s]).unwrap();
    let x_nominal: Vec<[f64; 4]> = states.iter().map(|y| sim.reduced(y)).collect();
    let z_nominal: Vec<Vec<f64>> = states.iter().map(|y| sim.observe(y, Sensor::Tissue)).collect();
    let (n, p) = (4, 2);
    let mut l = vec![0.0; T * 2 * n];
    let mut k = vec![0.0; T * n * p];
    let mut a = vec![0.0; T * n * n];
    let mut h = vec![0.0; (T + 1) * p * n];
    for t in 0..T {
        l[t * 2 * n + n + 1] = -0.3; // curvature command against the lateral deviation
        k[t * n * p] = 0.5;
        k[t * n * p + p + 1] = 0.5;
        for r in 0..n {
            a[t * n * n + r * n + r] = 1.0;
        }
    }
    for t in 0..=T {
        h[t * p * n] = 1.0;
        h[t * p * n + n + 1] = 1.0;
    }
    let controller = Controller {
        n,
        p,
        l,
        k,
        a,
        b: vec![0.0; T * n * 2],
        h,
    };
    let plan = ClosedLoopPlan {
        start: &start,
        x_nominal: &x_nominal,
        z_nominal: &z_nominal,
        controls: &controls,
        controller: &controller,
        sensor: Sensor::Tissue,
        band: None,
    };
    f(&plan)
}

fn simulator() -> Simulator {
    let mut scene = prototype_scene(0.04, 8.0);
    scene.uncertainty = Uncertainty::from_array([0.2, 0.02, 0.3, 0.3, 0.05, 0.003, 0.1, 0.8, 0.03]).unwrap();
    Simulator::new(scene, false).unwrap()
}

fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn a_seed_gives_the_same_runs_at_one_and_two_threads_and_run_by_run() {
    let sim = simulator();
    let runs = RunRange {
        seed: 7,
        first: 3,
        count: 12,
        keep_trajectories: 5,
    };
    let one = in_pool(1, || run(&sim, &runs));
    let two = in_pool(2, || run(&sim, &runs));
    assert_eq!(one, two);
    let mut single = RunTable::default();
    for i in 0..runs.count as u64 {
        let t = run(
            &sim,
            &RunRange {
                first: runs.first + i,
                count: 1,
                ..runs
            },
        );
        single.success.extend(t.success);
        single.collided.extend(t.collided);
        single.exited.extend(t.exited);
        single.in_target.extend(t.in_target);
        single.collision_obstacle.extend(t.collision_obstacle);
        single.collision_stage.extend(t.collision_stage);
        single.final_deviation.extend(t.final_deviation);
        single.trajectories.extend(t.trajectories);
        single.fell_back.extend(t.fell_back);
    }
    assert_eq!(one, single);
    // The noise is wide enough that the runs differ: some reach the target, some do not.
    let successes = one.success.iter().filter(|&&s| s).count();
    assert!(
        0 < successes && successes < runs.count,
        "{successes} of {} succeeded",
        runs.count
    );
    assert_eq!(one.trajectories.len(), 2);
}

#[test]
fn runs_on_the_streams_normals_are_the_streams_runs() {
    let sim = simulator();
    let runs = RunRange {
        seed: 11,
        first: 0,
        count: 8,
        keep_trajectories: 3,
    };
    let reference = run(&sim, &runs);
    let xi = normals_of_runs(runs.seed, runs.first, runs.count, T, NoiseMode::Persistent, 2);
    assert_eq!(xi.len(), runs.count * draw_size(T, NoiseMode::Persistent, 2));
    for threads in [1, 2] {
        let on_normals = in_pool(threads, || {
            with_plan(&sim, |plan| {
                monte_carlo_on_normals(&sim, plan, NoiseMode::Persistent, &xi, 3).unwrap()
            })
        });
        assert_eq!(on_normals, reference);
    }
    // A row of the wrong length is refused, naming the field.
    let err = with_plan(&sim, |plan| {
        monte_carlo_on_normals(&sim, plan, NoiseMode::Persistent, &xi[1..], 0).unwrap_err()
    });
    assert!(err.to_string().contains("normals"), "{err}");
}

#[test]
fn draws_from_a_runs_normals_are_its_draws_in_both_modes() {
    let sim = simulator();
    let (nominal, u) = (sim.config().nominal, sim.config().uncertainty);
    for mode in [NoiseMode::Persistent, NoiseMode::PerStage] {
        for run in [0, 5] {
            let xi = run_normals(3, run, 6, mode, 2);
            assert_eq!(xi.len(), draw_size(6, mode, 2));
            let d = draws_from_normals(&nominal, &u, &xi, 6, mode, 2).unwrap();
            assert_eq!(d, draw_run(&nominal, &u, 3, run, 6, mode, 2));
        }
    }
}
