//! PyO3 bindings: each method converts its arguments, calls one entry of the core
//! (`batch`, `alignment::accumulate_many`, `sparse_solve`) with the GIL released and
//! a panic guard, and converts the plain result into numpy arrays. Validation of
//! user input happens in the Python layer, which names files and rows; here the
//! shapes and indices are checked, so that no input reaches the core unchecked.
//!
//! Classes: `Detector` (planes, field), `TrackBatch` (hits of many tracks),
//! `AlignSpec` (what may move), `VertexOptions`, `FitConfig`, `SparseLdlt`.

//!
//! Files: `classes.rs` (the argument classes), `detector.rs` (`Detector` and its
//! methods), `sparse.rs` (`SparseLdlt`), `group.rs` (a hits table grouped by track).

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::IntoPyArray;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::alignment::{TrackOutcome, VertexOutcome, NDOF};
use crate::geometry::{Detector, MeasKind};
use crate::scatterers::Gradient;

mod classes;
mod detector;
mod group;
mod sparse;
mod yaml;

use classes::{PyAlignSpec, PyFitConfig, PyTrackBatch, PyVertexOptions};
use sparse::{sparse_ldlt_factor_values, PyLowerCsc, PySparseLdlt};

#[pyclass(frozen, name = "Detector", module = "kfalign._core")]
pub struct PyDetector {
    pub(crate) det: Detector,
}

pub(crate) fn shape_err(what: &str, got: &[usize], want: &str) -> PyErr {
    PyValueError::new_err(format!("{what}: shape {got:?}, expected {want}"))
}

/// Run `f` without the GIL in a pool of `threads` workers (0: all cores), a panic
/// turned into a RuntimeError: nothing from the core reaches Python as a crash. Every
/// binding whose work may use rayon goes through here: after a one-thread call the
/// calling thread is that pool's worker, so rayon work started outside `run` would stay
/// on it.
pub(crate) fn run<T: Send>(py: Python<'_>, threads: usize, f: impl FnOnce() -> T + Send) -> PyResult<T> {
    // the cap, once: std reads the cgroup quota files on every call
    static CAP: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let cap = *CAP.get_or_init(|| 4 * std::thread::available_parallelism().map_or(1, |n| n.get()).max(64));
    if threads > cap {
        return Err(PyValueError::new_err(format!("threads: {threads} is more than {cap} (0 uses every core)")));
    }
    let out = py.detach(|| {
        let guarded = |pool: &rayon::ThreadPool| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pool.install(f))).map_err(|p| {
                let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
                format!("internal error in kfalign's core (please report): {msg}")
            })
        };
        if threads == 1 {
            // The per-track and per-vertex entries (Millepede records, models) are called
            // once per group: a one-thread pool per calling thread, kept, not one per call,
            // whose one worker is the calling thread itself (no hand-over to another thread
            // per call). Such a pool survives a fork (multiprocessing); one with a worker
            // thread of its own (when the calling thread cannot join: it is in another
            // pool) does not, as the child has no copy of that thread, so a child builds
            // its own.
            thread_local! {
                static ONE: std::cell::RefCell<Option<(u32, bool, std::sync::Arc<rayon::ThreadPool>)>> = const { std::cell::RefCell::new(None) };
            }
            let pool = ONE.with(|cell| -> Result<std::sync::Arc<rayon::ThreadPool>, String> {
                let mut c = cell.borrow_mut();
                match &*c {
                    Some((pid, inline, pool)) if *inline || *pid == std::process::id() => Ok(pool.clone()),
                    _ => {
                        // a stale pool (a fork's copy) is not dropped: its thread is not here
                        std::mem::forget(c.take());
                        let (inline, pool) = match rayon::ThreadPoolBuilder::new().num_threads(1).use_current_thread().build() {
                            Ok(p) => (true, p),
                            Err(_) => (false, rayon::ThreadPoolBuilder::new().num_threads(1).build().map_err(|e| e.to_string())?),
                        };
                        let pool = std::sync::Arc::new(pool);
                        *c = Some((std::process::id(), inline, pool.clone()));
                        Ok(pool)
                    }
                }
            })?;
            return guarded(&pool);
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())?;
        guarded(&pool)
    });
    out.map_err(PyRuntimeError::new_err)
}

/// 1-d, 2-d and 3-d numpy arrays from flat row-major data.
pub(crate) fn a1<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>) -> Bound<'py, numpy::PyArray1<T>> {
    Array1::from_vec(v).into_pyarray(py)
}
pub(crate) fn a2<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, r: usize, c: usize) -> PyResult<Bound<'py, numpy::PyArray2<T>>> {
    Ok(Array2::from_shape_vec((r, c), v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))
}
pub(crate) fn a3<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, s: (usize, usize, usize)) -> PyResult<Bound<'py, numpy::PyArray3<T>>> {
    Ok(Array3::from_shape_vec(s, v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))
}


#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyDetector>()?;
    m.add_class::<PyTrackBatch>()?;
    m.add_class::<PyAlignSpec>()?;
    m.add_class::<PyVertexOptions>()?;
    m.add_class::<PyFitConfig>()?;
    m.add_class::<PySparseLdlt>()?;
    m.add_class::<PyLowerCsc>()?;
    m.add_function(wrap_pyfunction!(sparse_ldlt_factor_values, m)?)?;
    m.add_function(wrap_pyfunction!(yaml::parse_plain_yaml, m)?)?;
    m.add_function(wrap_pyfunction!(group::group_hits, m)?)?;
    // the one source of the names and of the number of dofs
    m.add("STATUS_NAMES", TrackOutcome::NAMES.to_vec())?;
    m.add("TRACK_OUTCOMES", TrackOutcome::NAMES.to_vec())?;
    m.add("VERTEX_OUTCOMES", VertexOutcome::NAMES.to_vec())?;
    m.add("NDOF", NDOF)?;
    m.add("DOF_NAMES", crate::alignment::derivative::DOF_NAMES.to_vec())?;
    m.add("GRADIENTS", Gradient::NAMES.to_vec())?;
    m.add("MEASUREMENT_KINDS", MeasKind::NAMES.to_vec())?;
    m.add("MEASUREMENT_DIMS", MeasKind::DIMS.to_vec())?;
    Ok(())
}

