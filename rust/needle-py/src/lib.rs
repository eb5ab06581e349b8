//! Python bindings of needle-core: conversions (`convert`), the error map (`errors`), GIL release.
//! No simulation logic lives here; a file per bound concept.

use needle_core::observation::Sensor;
use needle_core::{
    ACTUATION_NAMES, FD_STEPS, MAX_NODES, MAX_TETRAHEDRA, MAX_THREADS, MAX_TRIANGLES, PARAMETER_NAMES,
    PERSISTENT_NAMES, UNCERTAINTY_NAMES,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;

mod condensed;
mod convert;
mod errors;
mod fem;
mod geometry;
mod planner;
mod results;
mod simulator;
mod simulator3;
mod state;

/// rayon reads RAYON_NUM_THREADS when its pool first starts; an absurd count would try to spawn that
/// many threads there, inside some later call. Refused here, at import, naming the variable.
fn check_thread_count() -> PyResult<()> {
    if let Ok(value) = std::env::var("RAYON_NUM_THREADS") {
        if let Ok(n) = value.trim().parse::<u64>() {
            if n > MAX_THREADS as u64 {
                return Err(errors::value_error(
                    "RAYON_NUM_THREADS",
                    format!("must be at most {MAX_THREADS} threads, got {n}"),
                ));
            }
        }
    }
    Ok(())
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    check_thread_count()?;
    m.add_function(wrap_pyfunction!(fem::mesh_polygon, m)?)?;
    m.add_function(wrap_pyfunction!(fem::solve_static, m)?)?;
    m.add_function(wrap_pyfunction!(fem::solve_static_tetrahedra, m)?)?;
    m.add_class::<state::State>()?;
    m.add_class::<simulator::Simulator>()?;
    m.add_class::<simulator3::Simulator3>()?;
    m.add_class::<simulator3::State3>()?;
    m.add_class::<results::Linearization>()?;
    m.add_class::<results::MonteCarloRuns>()?;
    m.add_class::<condensed::Band>()?;
    m.add_class::<condensed::Band3>()?;
    m.add_class::<condensed::PlannerBand>()?;
    m.add_class::<condensed::PlannerBand3>()?;
    m.add_class::<planner::TreeSearch>()?;
    m.add_class::<planner::TreeSearch3>()?;
    m.add_function(wrap_pyfunction!(planner::reachability, m)?)?;
    m.add("PARAMETER_NAMES", PARAMETER_NAMES.to_vec())?;
    m.add(
        "PARAMETER_NAMES_3",
        needle_core::params::PARAMETER_NAMES_3.to_vec(),
    )?;
    m.add("PERSISTENT_NAMES", PERSISTENT_NAMES.to_vec())?;
    m.add("ACTUATION_NAMES", ACTUATION_NAMES.to_vec())?;
    m.add("UNCERTAINTY_NAMES", UNCERTAINTY_NAMES.to_vec())?;
    m.add("SENSORS", Sensor::NAMES.to_vec())?;
    m.add("MAX_NODES", MAX_NODES)?;
    m.add("MAX_TRIANGLES", MAX_TRIANGLES)?;
    m.add("MAX_TETRAHEDRA", MAX_TETRAHEDRA)?;
    m.add("MAX_THREADS", MAX_THREADS)?;
    let fd_steps = PyDict::new(m.py());
    for (name, step) in FD_STEPS.named() {
        fd_steps.set_item(name, step)?;
    }
    m.add("FD_STEPS", fd_steps)?;
    geometry::register(m)?;
    Ok(())
}
