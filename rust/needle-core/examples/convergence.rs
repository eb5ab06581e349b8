//! Mesh convergence of a straight insertion: displacement of a point near the target.
#[path = "../tests/common/mod.rs"]
mod common;
use common::prototype_scene;
use needle_core::Simulator;

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().unwrap()).collect();
    let (mu, fc) = (
        args.first().copied().unwrap_or(0.002),
        args.get(1).copied().unwrap_or(0.05),
    );
    for h in [2.8, 2.0, 1.4, 1.0] {
        let mut sc = prototype_scene(0.04, h);
        sc.nominal.friction = mu;
        sc.nominal.cutting_force = fc;
        let sim = Simulator::new(sc, false).unwrap();
        let s = sim.config().nominal;
        let (states, _) = sim
            .rollout(&sim.initial_state(), &vec![[2.0, 0.0]; 32], &[s])
            .unwrap();
        let y = states.last().unwrap();
        let p = sim.material_point([70.0, 45.0]);
        let d = sim.displacement_at(&y.displacements, &p);
        let w = sim.tip_pose(y);
        println!("h={h} nodes {} U(70,45)=({:.3},{:.3}) tip mat ({:.3},{:.4}) world ({:.3},{:.4}) head {:.5} L {:.1}", sim.mesh().nodes.len(), d[0], d[1], y.tip().pos[0], y.tip().pos[1], w[0], w[1], w[2], y.inserted_length);
    }
}
