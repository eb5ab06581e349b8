mod common;
use common::{prototype_scene, s_curve};
use needle_core::needle::arc;
use needle_core::Simulator;

#[test]
fn rigid_mode_tip_follows_the_analytic_arc() {
    let sim = Simulator::new(prototype_scene(0.04, 4.0), true).unwrap();
    let s = sim.config().nominal;
    let mut y = sim.initial_state();
    let (mut p, mut th): ([f64; 2], f64) = ([0.0, 40.0], 0.0);
    for (t, u) in s_curve().iter().enumerate() {
        y = sim.step(&y, *u, &s).unwrap().0;
        let k = u[1] / 60.0;
        // The analytic circle: centre at distance 1/κ left of the heading.
        let c = [p[0] - th.sin() / k, p[1] + th.cos() / k];
        let q = y.tip().pos;
        assert!(
            ((q[0] - c[0]).hypot(q[1] - c[1]) - 1.0 / k.abs()).abs() < 1e-9,
            "stage {t}"
        );
        (p, th) = arc(p, th, k, 2.0);
        assert!((q[0] - p[0]).abs() < 1e-12 && (q[1] - p[1]).abs() < 1e-12);
        assert!((y.heading - th).abs() < 1e-14);
    }
    assert!((y.inserted_length - 64.0).abs() < 1e-12);
}

#[test]
fn a_cloned_state_steps_bit_identically() {
    let sim = Simulator::new(prototype_scene(0.04, 3.0), false).unwrap();
    let s = sim.config().nominal;
    let (states, _) = sim.rollout(&sim.initial_state(), &s_curve()[..10], &[s]).unwrap();
    let mid = states[5].clone();
    let a = sim.rollout(&mid, &s_curve()[5..], &[s]).unwrap().0;
    let b = sim.rollout(&states[5], &s_curve()[5..], &[s]).unwrap().0;
    assert_eq!(a, b);
    assert_eq!(a[0], states[5]);
    assert_eq!(a[5], states[10]);
}

#[test]
fn needle_is_inextensible_and_straight_insertion_stays_on_axis() {
    let sim = Simulator::new(prototype_scene(0.04, 2.0), false).unwrap();
    let s = sim.config().nominal;
    let mut y = sim.initial_state();
    let (mut explicit_error, mut implicit_error) = (0.0, 0.0);
    for _ in 0..30 {
        let (next, _) = sim.step(&y, [2.0, 0.0], &s).unwrap();
        // The needle's world length against L before and after this step's own ΔU: an explicit
        // cut (sized under U_t) leaves the whole increment; the implicit cut (model §4 step 2 as
        // built) sizes the cut for the field after it and leaves only the secant's residual.
        let before_increment = {
            let mut z = next.clone();
            z.displacements = y.displacements.clone();
            sim.needle_world_length(&z)
        };
        let increment = sim.needle_world_length(&next) - before_increment;
        let drift = sim.needle_world_length(&next) - next.inserted_length;
        println!(
            "stage {:2}: step increment {increment:+.4} mm, world − L {drift:+.4} mm",
            next.stage
        );
        explicit_error += increment.abs();
        implicit_error += drift.abs();
        y = next;
    }
    // The secant is exact for a response linear in the cut: what is left is the kernel's
    // nonlinearity, an order of magnitude below the increment the explicit cut leaves (and nothing
    // accumulates: the next stage re-measures the shaft).
    assert!(
        implicit_error < 0.1 * explicit_error,
        "world − L summed {implicit_error} mm vs increments {explicit_error} mm"
    );
    // Mesh is not exactly symmetric, so the axis is kept to a small fraction of a mm.
    assert!((y.tip().pos[1] - 40.0).abs() < 0.05, "tip y {}", y.tip().pos[1]);
}

#[test]
fn bad_parameters_and_foreign_states_are_rejected() {
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let rigid = Simulator::new(prototype_scene(0.04, 4.0), true).unwrap();
    let mut s = sim.config().nominal;
    assert!(sim.step(&rigid.initial_state(), [2.0, 0.0], &s).is_err());
    assert!(sim.step(&sim.initial_state(), [f64::NAN, 0.0], &s).is_err());
    s.poisson_ratio = 0.5;
    assert!(sim.step(&sim.initial_state(), [2.0, 0.0], &s).is_err());
}

#[test]
fn snapshots_round_trip_through_bytes() {
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let s = sim.config().nominal;
    let snaps = sim
        .rollout_snapshots(&sim.initial_state(), &s_curve()[..6], &[s])
        .unwrap();
    assert_eq!(snaps.len(), 7);
    assert!(snaps[0].step.is_none());
    let y = &snaps[6];
    let back = needle_core::Snapshot::decode(&y.encode()).unwrap();
    assert_eq!(&back, y);
    assert_eq!(
        sim.step(&back.state, [2.0, 0.5], &s).unwrap(),
        sim.step(&y.state, [2.0, 0.5], &s).unwrap()
    );
    assert!(needle_core::Snapshot::decode(&y.encode()[..40]).is_err());
}

#[test]
fn every_single_bit_flip_of_an_encoded_state_is_rejected() {
    // A corrupted state must never load as a different one (the checksum covers every byte).
    let sim = Simulator::new(prototype_scene(0.04, 8.0), false).unwrap();
    let s = sim.config().nominal;
    let y = sim
        .rollout_snapshots(&sim.initial_state(), &s_curve()[..3], &[s])
        .unwrap()
        .pop()
        .unwrap();
    let bytes = y.encode();
    for bit in 0..8 * bytes.len() {
        let mut b = bytes.clone();
        b[bit / 8] ^= 1 << (bit % 8);
        assert!(
            needle_core::Snapshot::decode(&b).is_err(),
            "bit {bit} flipped and still decoded"
        );
    }
    for cut in [0, 8, bytes.len() / 2, bytes.len() - 1] {
        assert!(needle_core::Snapshot::decode(&bytes[..cut]).is_err());
    }
}

#[test]
fn a_state_of_a_simulator_with_another_target_is_rejected() {
    let sim = Simulator::new(prototype_scene(0.04, 8.0), false).unwrap();
    let mut other = prototype_scene(0.04, 8.0);
    other.target = needle_core::collision::Target::Disc {
        center: [80.0, 40.0],
        radius: 3.0,
    };
    let other = Simulator::new(other, false).unwrap();
    let y = other.initial_state();
    assert!(sim.step(&y, [2.0, 0.0], &sim.config().nominal).is_err());
}

#[test]
fn a_trajectory_steps_as_fresh_full_steps_do_after_a_perturbation() {
    // One trajectory carries its last new tip's kernel into the next step; a perturbation between
    // the two moves the tip, and the step must then use the moved tip's kernel, bit for bit.
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let s = sim.config().nominal;
    let mut tissue = sim.full_trajectory();
    let (mut carried, mut fresh) = (sim.initial_state(), sim.initial_state());
    for (t, &u) in s_curve()[..8].iter().enumerate() {
        carried = sim.step_in(&carried, u, &s, &mut tissue).unwrap().0;
        fresh = sim.step(&fresh, u, &s).unwrap().0;
        assert_eq!(carried, fresh, "stage {t}");
        let mut x = sim.reduced(&fresh);
        x[0] += 0.3;
        x[2] += 0.02;
        carried = sim.with_reduced_in(&carried, x, &s, &mut tissue).unwrap();
        fresh = sim.with_reduced_at(&fresh, x, &s).unwrap();
        assert_eq!(carried, fresh, "perturbed at stage {t}");
    }
}
