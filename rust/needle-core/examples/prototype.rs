//! Cross-check against the prototype figures of model §4; prints them.
#[path = "../tests/common/mod.rs"]
mod common;
use common::{prototype_scene, s_curve};
use needle_core::Simulator;

fn main() {
    for (e, h) in [(0.02, 2.0), (0.02, 1.0), (0.04, 2.0)] {
        let t0 = std::time::Instant::now();
        let sim = Simulator::new(prototype_scene(e, h), false).unwrap();
        let rigid = Simulator::new(prototype_scene(e, h), true).unwrap();
        let setup = t0.elapsed();
        let s = sim.config().nominal;
        let t1 = std::time::Instant::now();
        let (states, _) = sim.rollout(&sim.initial_state(), &s_curve(), &[s]).unwrap();
        let per_step = t1.elapsed() / 32;
        let (rs, _) = rigid.rollout(&rigid.initial_state(), &s_curve(), &[s]).unwrap();
        let y = states.last().unwrap();
        let r = rs.last().unwrap();
        let p = sim.material_point([60.0, 45.0]);
        let d = sim.displacement_at(&y.displacements, &p);
        let w = sim.tip_pose(y);
        let rw = rigid.tip_pose(r);
        let mt = y.tip().pos;
        let rt = r.tip().pos;
        println!(
            "E={e} h={h}: nodes {} setup {:?} step {:?}; |U(60,45)| {:.2} mm; world tip off rigid {:.2} mm, material tip {:.2} mm; tip {:?} rigid {:?}",
            sim.mesh().nodes.len(), setup, per_step, d[0].hypot(d[1]), (w[0] - rw[0]).hypot(w[1] - rw[1]), (mt[0] - rt[0]).hypot(mt[1] - rt[1]), mt, rt
        );
    }
}
