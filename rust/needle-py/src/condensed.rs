//! `_core.Band` / `_core.Band3`: the condensed tissue along a plan (model §11, §14), set up once
//! and shared by the runs and chunks that use it; `_core.PlannerBand` / `_core.PlannerBand3`: the
//! planner's growing band.

use pyo3::prelude::*;
use std::sync::Arc;

/// A band's Python class: `Band` in the plane, `Band3` in space, the same getters.
macro_rules! band_class {
    ($name:ident, $dim:literal) => {
        #[pyclass(module = "needle_py._core", frozen)]
        pub(crate) struct $name {
            pub(crate) inner: needle_core::condensed::Band<$dim>,
        }

        #[pymethods]
        impl $name {
            /// |S|, the band's free dofs.
            #[getter]
            fn dofs(&self) -> usize {
                self.inner.len()
            }
            /// Nodes with a dof in the band.
            #[getter]
            fn nodes(&self) -> usize {
                self.inner.n_nodes()
            }
            /// Bytes of the compliance C_SS and the index maps.
            #[getter]
            fn nbytes(&self) -> usize {
                self.inner.nbytes()
            }
            /// How far a tip may stray from the nominal shaft before its run takes full steps, mm.
            #[getter]
            fn margin(&self) -> f64 {
                self.inner.margin()
            }
            /// Distance from the nominal shaft within which nodes belong to the band, mm.
            #[getter]
            fn radius(&self) -> f64 {
                self.inner.radius()
            }
            #[getter]
            fn poisson_ratio(&self) -> f64 {
                self.inner.poisson_ratio()
            }
        }
    };
}

band_class!(Band, 2);
band_class!(Band3, 3);

/// A growing band's Python class: `PlannerBand` in the plane, `PlannerBand3` in space.
macro_rules! planner_band_class {
    ($name:ident, $dim:literal) => {
        #[pyclass(module = "needle_py._core", frozen)]
        pub(crate) struct $name {
            pub(crate) inner: Arc<needle_core::growing::GrowingBand<$dim>>,
        }

        #[pymethods]
        impl $name {
            /// |S| now, the band's free dofs.
            #[getter]
            fn dofs(&self) -> usize {
                self.inner.len()
            }
            /// Bytes of its compliance now.
            #[getter]
            fn nbytes(&self) -> usize {
                self.inner.nbytes()
            }
            /// The bound on `nbytes`: beyond it the band stops growing and uncovered nodes take full steps.
            #[getter]
            fn max_bytes(&self) -> usize {
                self.inner.max_bytes()
            }
            /// Nodes within this distance of a tip join the band before a step from it, mm.
            #[getter]
            fn radius(&self) -> f64 {
                self.inner.radius()
            }
        }
    };
}

planner_band_class!(PlannerBand, 2);
planner_band_class!(PlannerBand3, 3);
