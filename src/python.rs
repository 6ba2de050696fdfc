//! PyO3 bindings: each method converts its arguments, calls one entry of the core
//! (`batch`, `alignment::accumulate_many`, `sparse_solve`) with the GIL released and
//! a panic guard, and converts the plain result into numpy arrays. Validation of
//! user input happens in the Python layer, which names files and rows; here the
//! shapes and indices are checked, so that no input reaches the core unchecked.
//!
//! Classes: `Detector` (planes, field), `TrackBatch` (hits of many tracks),
//! `AlignSpec` (what may move), `VertexOptions`, `FitConfig`, `SparseLdlt`.

use nalgebra::{Matrix3, Vector3};
use numpy::ndarray::{Array1, Array2, Array3, ShapeBuilder};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::alignment::{accumulate_many, AlignSpec, TrackOutcome, VertexOptions, VertexOutcome, NDOF};
use crate::batch::{self, FitOutput, TrackModel};
use crate::by_state_dim;
use crate::fit::{FitConfig, Tracks};
use crate::geometry::{Bounds, Detector, MeasKind, Plane};
use crate::scatterers::Gradient;
use crate::sparse_solve::SparseLdlt;
use crate::vertex::{BeamSpot, MassHypothesis, VertexConfig};

#[pyclass(frozen, name = "Detector", module = "kfalign._core")]
pub struct PyDetector {
    det: Detector,
}

fn shape_err(what: &str, got: &[usize], want: &str) -> PyErr {
    PyValueError::new_err(format!("{what}: shape {got:?}, expected {want}"))
}

/// Run `f` without the GIL in a pool of `threads` workers (0: all cores), a panic
/// turned into a RuntimeError: nothing from the core reaches Python as a crash.
fn run<T: Send>(py: Python<'_>, threads: usize, f: impl FnOnce() -> T + Send) -> PyResult<T> {
    let cap = 4 * std::thread::available_parallelism().map_or(1, |n| n.get()).max(64);
    if threads > cap {
        return Err(PyValueError::new_err(format!("threads: {threads} is more than {cap} (0 uses every core)")));
    }
    let out = py.detach(|| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())?;
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pool.install(f))).map_err(|p| {
            let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
            format!("internal error in kfalign's core (please report): {msg}")
        })
    });
    out.map_err(PyRuntimeError::new_err)
}

/// 1-d, 2-d and 3-d numpy arrays from flat row-major data.
fn a1<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>) -> Bound<'py, numpy::PyArray1<T>> {
    Array1::from_vec(v).into_pyarray(py)
}
fn a2<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, r: usize, c: usize) -> PyResult<Bound<'py, numpy::PyArray2<T>>> {
    Ok(Array2::from_shape_vec((r, c), v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))
}
fn a3<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, s: (usize, usize, usize)) -> PyResult<Bound<'py, numpy::PyArray3<T>>> {
    Ok(Array3::from_shape_vec(s, v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))
}

/// The hits of many tracks: track t is hits offsets[t]..offsets[t+1]; p [GeV] (NaN:
/// unknown) and q (0: unknown) per track. Built once, fitted and accumulated many times.
#[pyclass(frozen, name = "TrackBatch", module = "kfalign._core")]
pub struct PyTrackBatch(Tracks);

#[pymethods]
impl PyTrackBatch {
    #[new]
    fn new(plane: PyReadonlyArray1<i64>, m: PyReadonlyArray2<f64>, sigma: PyReadonlyArray2<f64>, offsets: PyReadonlyArray1<i64>, p: PyReadonlyArray1<f64>, q: PyReadonlyArray1<f64>) -> PyResult<Self> {
        let (mv, sv) = (m.as_array(), sigma.as_array());
        if mv.ncols() != 2 || sv.ncols() != 2 {
            return Err(PyValueError::new_err("m and sigma must have shape (N, 2)"));
        }
        let flat = |a: numpy::ndarray::ArrayView2<f64>| a.iter().copied().collect::<Vec<f64>>();
        let vec = |a: &PyReadonlyArray1<f64>| a.as_array().to_vec();
        Tracks::new(&plane.as_array().to_vec(), &flat(mv), &flat(sv), &offsets.as_array().to_vec(), &vec(&p), &vec(&q)).map(PyTrackBatch).map_err(PyValueError::new_err)
    }
    #[getter]
    fn n_tracks(&self) -> usize {
        self.0.len()
    }
    #[getter]
    fn n_hits(&self) -> usize {
        self.0.hits.len()
    }
    fn __len__(&self) -> usize {
        self.0.len()
    }
}

/// What may move: per plane its alignable (-1: none), per alignable its frame (origin,
/// axes as columns) and the index of each of its NDOF dofs among the n_par free
/// parameters (-1: not free); the gradient's treatment of the scattering.
#[pyclass(frozen, name = "AlignSpec", module = "kfalign._core")]
pub struct PyAlignSpec(AlignSpec);

#[pymethods]
impl PyAlignSpec {
    #[new]
    #[pyo3(signature = (plane_alignable, frame_origin, frame_axes, par_index, n_par, gradient="marginal"))]
    fn new(plane_alignable: PyReadonlyArray1<i32>, frame_origin: PyReadonlyArray2<f64>, frame_axes: PyReadonlyArray3<f64>, par_index: PyReadonlyArray2<i64>, n_par: usize, gradient: &str) -> PyResult<Self> {
        let Some(gradient) = Gradient::from_name(gradient) else {
            return Err(PyValueError::new_err(format!("gradient {gradient:?}: one of {:?} expected", Gradient::NAMES)));
        };
        let (pa, fo, fa, pi) = (plane_alignable.as_array(), frame_origin.as_array(), frame_axes.as_array(), par_index.as_array());
        let nal = fo.shape()[0];
        if fo.shape() != [nal, 3] || fa.shape() != [nal, 3, 3] || pi.shape() != [nal, NDOF] {
            return Err(PyValueError::new_err(format!("alignment spec: shapes (P,), (A,3), (A,3,3), (A,{NDOF}) expected")));
        }
        if pa.iter().any(|&a| a >= nal as i32) || pi.iter().any(|&i| i >= n_par as i64 || i < -1) {
            return Err(PyValueError::new_err("alignment spec: index out of range"));
        }
        Ok(PyAlignSpec(AlignSpec {
            plane_alignable: pa.to_vec(),
            frame_origin: (0..nal).map(|a| Vector3::new(fo[[a, 0]], fo[[a, 1]], fo[[a, 2]])).collect(),
            frame_axes: (0..nal).map(|a| Matrix3::from_fn(|r, c| fa[[a, r, c]])).collect(),
            par_index: (0..nal).map(|a| std::array::from_fn(|k| pi[[a, k]] as i32)).collect(),
            n_par,
            gradient,
        }))
    }
    #[getter]
    fn n_par(&self) -> usize {
        self.0.n_par
    }
    #[getter]
    fn gradient(&self) -> &'static str {
        self.0.gradient.name()
    }
}

/// Vertex options: the vertex chi2/ndf cut (for the accumulation and the export), an
/// optional beam spot (x, y, sigma_x, sigma_y) and mass constraint.
#[pyclass(frozen, name = "VertexOptions", module = "kfalign._core")]
pub struct PyVertexOptions(VertexOptions);

#[pymethods]
impl PyVertexOptions {
    #[new]
    #[pyo3(signature = (max_chi2_ndf=f64::INFINITY, beamspot=None, mother_mass=None, daughter_masses=None))]
    fn new(max_chi2_ndf: f64, beamspot: Option<(f64, f64, f64, f64)>, mother_mass: Option<f64>, daughter_masses: Option<Vec<f64>>) -> Self {
        let fit = VertexConfig {
            beamspot: beamspot.map(|b| BeamSpot { xy: [b.0, b.1], sigma: [b.2, b.3] }),
            mass: mother_mass.map(|mm| MassHypothesis { mother: mm, daughters: daughter_masses.unwrap_or_default() }),
            ..VertexConfig::default()
        };
        PyVertexOptions(VertexOptions { fit, max_chi2_ndf })
    }
}

impl PyDetector {
    /// The batch, checked against this detector.
    fn checked<'a>(&self, batch: &'a PyTrackBatch, cfg: &FitConfig) -> PyResult<&'a Tracks> {
        batch.0.check(&self.det, cfg.max_hits_per_track).map_err(PyValueError::new_err)?;
        Ok(&batch.0)
    }
    fn checked_spec<'a>(&self, spec: &'a PyAlignSpec) -> PyResult<&'a AlignSpec> {
        if spec.0.plane_alignable.len() != self.det.planes.len() {
            return Err(PyValueError::new_err(format!("alignment spec: {} planes, the detector has {}", spec.0.plane_alignable.len(), self.det.planes.len())));
        }
        Ok(&spec.0)
    }
    fn one_track<'a>(&self, batch: &'a PyTrackBatch, track: usize, cfg: &FitConfig) -> PyResult<&'a Tracks> {
        if track >= batch.0.len() {
            return Err(PyValueError::new_err(format!("track {track}: the batch has {} tracks", batch.0.len())));
        }
        batch.0.check_track(&self.det, track, cfg.max_hits_per_track).map_err(PyValueError::new_err)?;
        Ok(&batch.0)
    }
}

fn cfg_of(fit: Option<PyRef<'_, PyFitConfig>>) -> FitConfig {
    fit.map(|f| f.0.clone()).unwrap_or_default()
}

#[pymethods]
impl PyDetector {
    #[new]
    #[pyo3(signature = (origin, rotation, kind, sigma, x_over_x0, bounds_kind, bounds, field=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        origin: PyReadonlyArray2<f64>,
        rotation: PyReadonlyArray3<f64>,
        kind: PyReadonlyArray1<i32>,
        sigma: PyReadonlyArray2<f64>,
        x_over_x0: PyReadonlyArray1<f64>,
        bounds_kind: PyReadonlyArray1<i32>,
        bounds: PyReadonlyArray2<f64>,
        field: Option<PyReadonlyArray1<f64>>,
    ) -> PyResult<Self> {
        let (o, r, k, s, x, bk, b) = (origin.as_array(), rotation.as_array(), kind.as_array(), sigma.as_array(), x_over_x0.as_array(), bounds_kind.as_array(), bounds.as_array());
        let n = o.shape()[0];
        if o.shape() != [n, 3] {
            return Err(shape_err("origin", o.shape(), "(P, 3)"));
        }
        if r.shape() != [n, 3, 3] {
            return Err(shape_err("rotation", r.shape(), "(P, 3, 3)"));
        }
        if k.len() != n || x.len() != n || bk.len() != n {
            return Err(PyValueError::new_err("kind, x_over_x0, bounds_kind: length must equal the number of planes"));
        }
        if s.shape() != [n, 2] || b.shape() != [n, 4] {
            return Err(PyValueError::new_err("sigma and bounds must have shapes (P, 2) and (P, 4)"));
        }
        let mut planes = Vec::with_capacity(n);
        for i in 0..n {
            let kind = MeasKind::from_code(k[i]).ok_or_else(|| PyValueError::new_err(format!("plane {i}: unknown measurement code {}", k[i])))?;
            let bounds = match bk[i] {
                0 => Bounds::None,
                1 => Bounds::Box { u: [b[[i, 0]], b[[i, 1]]], v: [b[[i, 2]], b[[i, 3]]] },
                2 => Bounds::Polar { r: [b[[i, 0]], b[[i, 1]]], phi: [b[[i, 2]], b[[i, 3]]] },
                c => return Err(PyValueError::new_err(format!("plane {i}: unknown bounds code {c}"))),
            };
            planes.push(Plane {
                origin: Vector3::new(o[[i, 0]], o[[i, 1]], o[[i, 2]]),
                rot: Matrix3::from_fn(|a, c| r[[i, a, c]]),
                kind,
                sigma: [s[[i, 0]], s[[i, 1]]],
                x_over_x0: x[i],
                bounds,
            });
        }
        let field = match field {
            Some(f) => {
                let f = f.as_array();
                if f.len() != 3 {
                    return Err(shape_err("field", f.shape(), "(3,)"));
                }
                Some(Vector3::new(f[0], f[1], f[2]))
            }
            None => None,
        };
        Ok(PyDetector { det: Detector::new(planes, field) })
    }

    #[getter]
    fn state_dim(&self) -> usize {
        batch::state_dim(&self.det)
    }

    #[getter]
    fn n_planes(&self) -> usize {
        self.det.planes.len()
    }

    /// Fit every track of the batch. Returns a dict of numpy arrays (see kfalign.fit).
    #[pyo3(signature = (batch, fit=None, threads=0, global_cov=false))]
    fn fit<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, fit: Option<PyRef<'_, PyFitConfig>>, threads: usize, global_cov: bool) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let tr = self.checked(&batch, &cfg)?;
        let det = &self.det;
        let o: FitOutput = run(py, threads, || by_state_dim!(det, fit_all_of(det, tr, &cfg, global_cov)))?;
        let (nt, nh, d) = (tr.len(), tr.hits.len(), o.d);
        let dict = PyDict::new(py);
        dict.set_item("status", a1(py, o.status))?;
        dict.set_item("chi2", a1(py, o.chi2))?;
        dict.set_item("ndf", a1(py, o.ndf))?;
        dict.set_item("niter", a1(py, o.niter))?;
        dict.set_item("z", a1(py, o.z))?;
        dict.set_item("state", a2(py, o.state, nt, d)?)?;
        dict.set_item("covariance", a3(py, o.cov, (nt, d, d))?)?;
        dict.set_item("residual", a2(py, o.residual, nh, 2)?)?;
        dict.set_item("pull", a2(py, o.pull, nh, 2)?)?;
        dict.set_item("r_diag", a2(py, o.r_diag, nh, 2)?)?;
        if global_cov {
            dict.set_item("hch_trace", a1(py, o.hch_trace))?;
        }
        Ok(dict)
    }

    /// Fit every track and accumulate the alignment normal equations b, M over the
    /// free parameters (see `alignment`). Tracks with chi2/ndf above `max_chi2_ndf`
    /// are not accumulated. groups (offsets into the tracks) with `vertex`: groups of
    /// two or more tracks are vertices. Deterministic for any number of threads. sparse:
    /// M block-sparse, returned as the CSR arrays M_indptr, M_indices, M_data of the
    /// full symmetric M (each parameter must then belong to one alignable dof).
    #[pyo3(signature = (batch, spec, max_chi2_ndf=f64::INFINITY, local=false, fit=None, threads=0, groups=None, vertex=None, sparse=false))]
    #[allow(clippy::too_many_arguments)]
    fn accumulate<'py>(
        &self,
        py: Python<'py>,
        batch: PyRef<'_, PyTrackBatch>,
        spec: PyRef<'_, PyAlignSpec>,
        max_chi2_ndf: f64,
        local: bool,
        fit: Option<PyRef<'_, PyFitConfig>>,
        threads: usize,
        groups: Option<PyReadonlyArray1<i64>>,
        vertex: Option<PyRef<'_, PyVertexOptions>>,
        sparse: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let (tr, spec) = (self.checked(&batch, &cfg)?, self.checked_spec(&spec)?);
        let nt = tr.len();
        let groups: Vec<usize> = match groups {
            Some(g) => g.as_array().iter().map(|&o| o.max(0) as usize).collect(),
            None => (0..=nt).collect(),
        };
        if groups.first().copied().unwrap_or(0) != 0 || groups.last().copied().unwrap_or(0) != nt || groups.windows(2).any(|w| w[0] >= w[1]) {
            return Err(PyValueError::new_err("groups must rise strictly from 0 to the number of tracks"));
        }
        let vtx = vertex.as_ref().map(|v| &v.0);
        let det = &self.det;
        let (mut acc, info, vinfo, csr) = run(py, threads, || {
            let (acc, info, vinfo) = by_state_dim!(det, accumulate_many(det, tr, &groups, &cfg, spec, max_chi2_ndf, local, vtx, sparse))?;
            let csr = acc.sparse.as_ref().map(|s| s.to_csr());
            Ok::<_, String>((acc, info, vinfo, csr))
        })?
        .map_err(PyValueError::new_err)?;
        let dict = PyDict::new(py);
        dict.set_item("b", a1(py, std::mem::take(&mut acc.b)))?;
        match csr {
            // the full symmetric M as CSR (scipy.sparse.csr_matrix((data, indices, indptr))), int32
            // indices unless the non-zeros exceed them
            Some((indptr, indices, data)) => {
                if indptr.last().copied().unwrap_or(0) <= i32::MAX as i64 {
                    dict.set_item("M_indptr", a1(py, indptr.iter().map(|&x| x as i32).collect()))?;
                    dict.set_item("M_indices", a1(py, indices))?;
                } else {
                    dict.set_item("M_indptr", a1(py, indptr))?;
                    dict.set_item("M_indices", a1(py, indices.iter().map(|&x| x as i64).collect()))?;
                }
                dict.set_item("M_data", a1(py, data))?;
            }
            None => dict.set_item("M", a2(py, std::mem::take(&mut acc.m), spec.n_par, spec.n_par)?)?,
        }
        dict.set_item("chi2", acc.chi2)?;
        dict.set_item("ndf", acc.ndf)?;
        dict.set_item("tracks", acc.tracks)?;
        dict.set_item("hits", a1(py, std::mem::take(&mut acc.hits)))?;
        dict.set_item("track_status", a1(py, info.iter().map(|i| i.0 as i32).collect()))?;
        dict.set_item("track_chi2", a1(py, info.iter().map(|i| i.1).collect()))?;
        dict.set_item("track_ndf", a1(py, info.iter().map(|i| i.2).collect()))?;
        dict.set_item("vertex_status", a1(py, vinfo.iter().map(|v| v.0 as i32).collect()))?;
        dict.set_item("vertex_chi2", a1(py, vinfo.iter().map(|v| v.1).collect()))?;
        dict.set_item("vertex_ndf", a1(py, vinfo.iter().map(|v| v.2).collect()))?;
        dict.set_item("vertex_ntracks", a1(py, vinfo.iter().map(|v| v.3).collect()))?;
        dict.set_item("vertex_position", a2(py, vinfo.iter().flat_map(|v| v.4).collect(), vinfo.len(), 3)?)?;
        Ok(dict)
    }

    /// Fit the tracks of one vertex (the whole batch), fit their common vertex, and return
    /// the constrained residuals and H C H^T over all their rows (tracks in order, rows
    /// in site order) without refitting the tracks.
    #[pyo3(signature = (batch, vertex=None, fit=None))]
    fn vertex_fit<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, vertex: Option<PyRef<'_, PyVertexOptions>>, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let tr = self.checked(&batch, &cfg)?;
        let vcfg = vertex.map(|v| v.0.fit.clone()).unwrap_or_default();
        let det = &self.det;
        let o = run(py, 1, || by_state_dim!(det, vertex_solution_of(det, tr, &cfg, &vcfg)))?.map_err(PyValueError::new_err)?;
        let (nr, d, nv, m) = (o.residual.len(), o.d, tr.len(), o.theta.len());
        let dict = PyDict::new(py);
        dict.set_item("residual", a1(py, o.residual))?;
        dict.set_item("HCH", a2(py, o.hch, nr, nr)?)?;
        dict.set_item("V", a1(py, o.var))?;
        dict.set_item("row_track", a1(py, o.row_track))?;
        dict.set_item("row_hit", a1(py, o.row_hit))?;
        dict.set_item("row_coord", a1(py, o.row_coord))?;
        dict.set_item("chi2_tracks", a1(py, o.chi2_tracks))?;
        dict.set_item("chi2_vertex", o.chi2_vertex)?;
        dict.set_item("ndf_vertex", o.ndf_vertex)?;
        dict.set_item("vertex", a1(py, o.theta[..3].to_vec()))?;
        dict.set_item("theta", a1(py, o.theta))?;
        dict.set_item("theta_cov", a2(py, o.theta_cov, m, m)?)?;
        dict.set_item("z0", o.z0)?;
        dict.set_item("outer_iterations", o.outer_iterations)?;
        // the vertex fit's inputs: each track's reference state at z0 and its covariance
        dict.set_item("ref_p", a2(py, o.ref_p, nv, d)?)?;
        dict.set_item("ref_cov", a3(py, o.ref_cov, (nv, d, d))?)?;
        dict.set_item("p_new", a2(py, o.p_new, nv, d)?)?;
        Ok(dict)
    }

    /// Fit track `track` of the batch and export its linearised model at the solution,
    /// for other tools (Millepede-II records): the transports F_s and offsets b_s
    /// (x_{s+1} = F_s x_s + b_s + w_s), process noise Q_s = cov(w_s), the measurement
    /// rows (h, variance, linearised measurement, residual at the fitted states, site,
    /// hit, coordinate) and the alignment derivatives of every row (dr/dalpha for the
    /// NDOF dofs) and their parameter indices. ValueError: no alignment derivative.
    #[pyo3(signature = (batch, spec, track=0, fit=None))]
    fn track_model<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, spec: PyRef<'_, PyAlignSpec>, track: usize, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let (tr, spec) = (self.one_track(&batch, track, &cfg)?, self.checked_spec(&spec)?);
        let det = &self.det;
        let mdl = run(py, 1, || by_state_dim!(det, track_model_of(det, tr, track, &cfg, spec)))?.map_err(PyValueError::new_err)?;
        let dict = PyDict::new(py);
        model_into(py, mdl, &dict)?;
        Ok(dict)
    }

    /// The linear model of one vertex (the whole batch) for Millepede-II records: fit
    /// the tracks as `accumulate` does (status 6: chi2/ndf above `max_chi2_ndf`), export
    /// each good track's `track_model` (status 7: no alignment derivative), fit their
    /// common vertex and, per vertex track, the reference site, F = dp/dx_ref, the
    /// material kinks between the reference site and z0 (G_m, Q_m: p moves by G_m w_m,
    /// cov(w_m) = Q_m), the reference state p, the fitted p' = h(v, q) and its Jacobians
    /// dp/dv, dp/dq at the fitted vertex, and with a mass constraint the gradient of m^2
    /// over theta. vertex_status as in `accumulate`.
    #[pyo3(signature = (batch, spec, vertex, max_chi2_ndf=f64::INFINITY, fit=None))]
    fn vertex_model<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, spec: PyRef<'_, PyAlignSpec>, vertex: PyRef<'_, PyVertexOptions>, max_chi2_ndf: f64, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let (tr, spec) = (self.checked(&batch, &cfg)?, self.checked_spec(&spec)?);
        let (det, vo) = (&self.det, &vertex.0);
        let vm = run(py, 1, || by_state_dim!(det, vertex_model_of(det, tr, 0, tr.len(), &cfg, vo, spec, max_chi2_ndf)))?.map_err(PyRuntimeError::new_err)?;
        vertex_model_into(py, vm)
    }

    /// Fit track `track` of the batch and return its full residual covariance
    /// R = V - H C H^T over the measured coordinates, with the hit index and coordinate
    /// (0 = u, 1 = v) of each row, the residuals, and the smoothed states and z of all sites.
    #[pyo3(signature = (batch, track=0, fit=None))]
    fn track_covariance<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, track: usize, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let tr = self.one_track(&batch, track, &cfg)?;
        let det = &self.det;
        let o = run(py, 1, || by_state_dim!(det, track_covariance_of(det, tr, track, &cfg)))?;
        let dict = PyDict::new(py);
        dict.set_item("status", o.status)?;
        dict.set_item("chi2", o.chi2)?;
        dict.set_item("ndf", o.ndf)?;
        if !o.r.is_empty() || o.status == TrackOutcome::Ok as i32 || o.status == TrackOutcome::NotConverged as i32 {
            let (nr, n, d) = (o.residual.len(), o.site_z.len(), o.d);
            dict.set_item("R", a2(py, o.r, nr, nr)?)?;
            dict.set_item("row_hit", a1(py, o.row_hit))?;
            dict.set_item("row_coord", a1(py, o.row_coord))?;
            dict.set_item("residual", a1(py, o.residual))?;
            dict.set_item("site_states", a2(py, o.site_states, n, d)?)?;
            dict.set_item("site_z", a1(py, o.site_z))?;
            dict.set_item("site_plane", a1(py, o.site_plane))?;
        }
        Ok(dict)
    }
}

// The core's generic entries under names `by_state_dim!` can call with a turbofish.
fn fit_all_of<const D: usize>(det: &Detector, tr: &Tracks, cfg: &FitConfig, global: bool) -> FitOutput {
    batch::fit_all::<D>(det, tr, cfg, global)
}
fn vertex_solution_of<const D: usize>(det: &Detector, tr: &Tracks, cfg: &FitConfig, vcfg: &VertexConfig) -> Result<batch::VertexSolution, String> {
    batch::vertex_solution::<D>(det, tr, cfg, vcfg)
}
fn track_model_of<const D: usize>(det: &Detector, tr: &Tracks, t: usize, cfg: &FitConfig, spec: &AlignSpec) -> Result<TrackModel, String> {
    batch::track_model::<D>(det, tr, t, cfg, spec)
}
#[allow(clippy::too_many_arguments)]
fn vertex_model_of<const D: usize>(det: &Detector, tr: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, cut: f64) -> Result<batch::VertexModel, String> {
    batch::vertex_model::<D>(det, tr, t0, t1, cfg, vo, spec, cut)
}
fn track_covariance_of<const D: usize>(det: &Detector, tr: &Tracks, t: usize, cfg: &FitConfig) -> batch::TrackCovariance {
    batch::track_covariance::<D>(det, tr, t, cfg)
}

/// A track model's arrays into `dict` (status, chi2, ndf always; the rest for a fitted track).
fn model_into(py: Python<'_>, m: TrackModel, dict: &Bound<'_, PyDict>) -> PyResult<()> {
    dict.set_item("status", m.status)?;
    dict.set_item("chi2", m.chi2)?;
    dict.set_item("ndf", m.ndf)?;
    if m.site_z.is_empty() {
        return Ok(());
    }
    let (n, nr, d) = (m.site_z.len(), m.var.len(), m.d);
    dict.set_item("site_z", a1(py, m.site_z))?;
    dict.set_item("site_plane", a1(py, m.site_plane))?;
    dict.set_item("states", a2(py, m.states, n, d)?)?;
    dict.set_item("F", a3(py, m.f, (n - 1, d, d))?)?;
    dict.set_item("Q", a3(py, m.q, (n - 1, d, d))?)?;
    // the affine part of the transports: x_{s+1} = F_s x_s + b_s + w_s
    dict.set_item("b", a2(py, m.b, n - 1, d)?)?;
    dict.set_item("row_site", a1(py, m.row_site))?;
    dict.set_item("h", a2(py, m.h, nr, d)?)?;
    dict.set_item("V", a1(py, m.var))?;
    dict.set_item("m_lin", a1(py, m.m_lin))?;
    dict.set_item("residual", a1(py, m.residual))?;
    dict.set_item("row_hit", a1(py, m.row_hit))?;
    dict.set_item("row_coord", a1(py, m.row_coord))?;
    dict.set_item("dalpha", a2(py, m.dalpha, nr, NDOF)?)?;
    dict.set_item("dalpha_index", a2(py, m.dalpha_index, nr, NDOF)?)?;
    Ok(())
}

fn vertex_model_into(py: Python<'_>, vm: batch::VertexModel) -> PyResult<Bound<'_, PyDict>> {
    let dict = PyDict::new(py);
    let tracks = PyList::empty(py);
    for (info, mdl) in vm.tracks {
        let d = PyDict::new(py);
        if let Some(m) = mdl {
            model_into(py, m, &d)?;
        }
        d.set_item("status", info.0 as i32)?;
        d.set_item("chi2", info.1)?;
        d.set_item("ndf", info.2)?;
        tracks.append(d)?;
    }
    dict.set_item("tracks", tracks)?;
    dict.set_item("vertex_tracks", a1(py, vm.vertex_tracks))?;
    let (st, chi2, ndf, _, v) = vm.outcome;
    dict.set_item("vertex_status", st as i32)?;
    dict.set_item("vertex_chi2", chi2)?;
    dict.set_item("vertex_ndf", ndf)?;
    dict.set_item("vertex_position", a1(py, v.to_vec()))?;
    if st != VertexOutcome::Used || vm.theta.is_empty() {
        return Ok(dict);
    }
    let (d, nv, nk, m) = (vm.d, vm.ref_site.len(), vm.kink_track.len(), vm.theta.len());
    dict.set_item("z0", vm.z0)?;
    dict.set_item("theta", a1(py, vm.theta))?;
    dict.set_item("theta_cov", a2(py, vm.theta_cov, m, m)?)?;
    dict.set_item("ref_site", a1(py, vm.ref_site))?;
    dict.set_item("ref_p", a2(py, vm.ref_p, nv, d)?)?;
    dict.set_item("ref_cov", a3(py, vm.ref_cov, (nv, d, d))?)?;
    dict.set_item("F_tot", a3(py, vm.f_tot, (nv, d, d))?)?;
    dict.set_item("p_new", a2(py, vm.p_new, nv, d)?)?;
    dict.set_item("dp_dv", a3(py, vm.dp_dv, (nv, d, 3))?)?;
    dict.set_item("dp_dq", a3(py, vm.dp_dq, (nv, d, d - 2))?)?;
    dict.set_item("kink_track", a1(py, vm.kink_track))?;
    dict.set_item("kink_G", a3(py, vm.kink_g, (nk, d, d))?)?;
    dict.set_item("kink_Q", a3(py, vm.kink_q, (nk, d, d))?)?;
    if let Some((m2, g)) = vm.mass {
        dict.set_item("mass2", m2)?;
        dict.set_item("mass_gradient", a1(py, g))?;
    }
    Ok(dict)
}

/// The track fit's options, one object for every method that fits
/// (`kfalign.fit.FitOptions.core_kwargs` builds it); picklable, for Dask workers.
#[pyclass(name = "FitConfig", module = "kfalign._core", frozen)]
#[derive(Clone)]
pub struct PyFitConfig(FitConfig);

type FitConfigArgs = (f64, f64, usize, f64, (f64, f64, f64), bool, usize);

#[pymethods]
impl PyFitConfig {
    /// mass [GeV] for beta in Highland; default_p [GeV] for tracks without p;
    /// seed_sigma: prior widths of the seed (NaN: automatic, see `fit::seed_sigma`);
    /// max_hits_per_track: a longer track is refused (memory grows as its square).
    #[new]
    #[pyo3(signature = (mass=0.13957, default_p=10.0, max_iter=10, tol_chi2=1e-3, seed_sigma=(f64::NAN, f64::NAN, f64::NAN), material=true, max_hits_per_track=1000))]
    fn new(mass: f64, default_p: f64, max_iter: usize, tol_chi2: f64, seed_sigma: (f64, f64, f64), material: bool, max_hits_per_track: usize) -> Self {
        PyFitConfig(FitConfig { mass, default_p, max_iter, tol_chi2, seed_sigma: [seed_sigma.0, seed_sigma.1, seed_sigma.2], material, max_hits_per_track })
    }
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, FitConfigArgs)> {
        let c = &slf.get().0;
        let s = c.seed_sigma;
        Ok((slf.get_type().into_any(), (c.mass, c.default_p, c.max_iter, c.tol_chi2, (s[0], s[1], s[2]), c.material, c.max_hits_per_track)))
    }
    fn __repr__(&self) -> String {
        let c = &self.0;
        format!("FitConfig(mass={}, default_p={}, max_iter={}, tol_chi2={}, seed_sigma={:?}, material={}, max_hits_per_track={})", c.mass, c.default_p, c.max_iter, c.tol_chi2, c.seed_sigma, c.material, c.max_hits_per_track)
    }
}

/// Sparse LDL^T of a symmetric (indefinite) matrix, held for many solves (see sparse_solve.rs).
#[pyclass(frozen, name = "SparseLdlt", module = "kfalign._core")]
struct PySparseLdlt {
    inner: SparseLdlt,
}

fn usize_vec(a: &[i64], what: &str) -> PyResult<Vec<usize>> {
    a.iter()
        .map(|&v| usize::try_from(v).map_err(|_| PyValueError::new_err(format!("{what}: negative entry {v}"))))
        .collect()
}

#[pymethods]
impl PySparseLdlt {
    /// Factorise the n x n symmetric matrix given in full as CSC (indptr, indices, data;
    /// no duplicates). signs: expected pivot sign per row (+1/-1); a pivot of the wrong sign
    /// or below eps in magnitude is replaced by +-delta. threads <= 1: sequential.
    #[new]
    #[pyo3(signature = (n, indptr, indices, data, signs, eps, delta, threads = 1))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        n: usize,
        indptr: PyReadonlyArray1<i64>,
        indices: PyReadonlyArray1<i64>,
        data: PyReadonlyArray1<f64>,
        signs: PyReadonlyArray1<i8>,
        eps: f64,
        delta: f64,
        threads: usize,
    ) -> PyResult<Self> {
        let cp = usize_vec(indptr.as_slice()?, "indptr")?;
        let ri = usize_vec(indices.as_slice()?, "indices")?;
        let v = data.as_slice()?.to_vec();
        let sg = signs.as_slice()?.to_vec();
        let inner = py
            .detach(move || SparseLdlt::factorize(n, cp, ri, v, &sg, eps, delta, threads))
            .map_err(PyValueError::new_err)?;
        Ok(Self { inner })
    }

    /// Solve K X = B for B of shape (n,) or (n, k); up to `refine` refinement steps on the
    /// unregularised K until the relative residual is below tol. Returns (X, residual);
    /// residual is NaN with refine = 0.
    #[pyo3(signature = (b, refine = 10, tol = 1e-14))]
    fn solve<'py>(&self, py: Python<'py>, b: &Bound<'py, PyAny>, refine: usize, tol: f64) -> PyResult<(Bound<'py, PyAny>, f64)> {
        let n = self.inner.n();
        let (data, k, one_d) = if let Ok(a) = b.extract::<PyReadonlyArray1<f64>>() {
            (a.as_array().to_vec(), 1, true)
        } else {
            let a: PyReadonlyArray2<f64> = b.extract()?;
            let a = a.as_array();
            if a.nrows() != n {
                return Err(shape_err("b", a.shape(), &format!("({n}, k)")));
            }
            (a.t().iter().copied().collect::<Vec<f64>>(), a.ncols(), false)
        };
        let inner = &self.inner;
        let (x, res) = py.detach(|| inner.solve(&data, k, refine, tol)).map_err(PyValueError::new_err)?;
        let out = if one_d {
            Array1::from_vec(x).into_pyarray(py).into_any()
        } else {
            Array2::from_shape_vec((n, k).f(), x).expect("shape").into_pyarray(py).into_any()
        };
        Ok((out, res))
    }

    #[getter]
    fn n(&self) -> usize {
        self.inner.n()
    }

    /// pivots replaced by +-delta
    #[getter]
    fn n_regularized(&self) -> usize {
        self.inner.n_regularized()
    }

    /// stored values of the factor L (a memory measure)
    #[getter]
    fn factor_nnz(&self) -> usize {
        self.inner.factor_nnz()
    }

    /// D, in the factor's (permuted) order
    #[getter]
    fn pivots<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<f64>> {
        Array1::from_vec(self.inner.pivots().to_vec()).into_pyarray(py)
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyDetector>()?;
    m.add_class::<PyTrackBatch>()?;
    m.add_class::<PyAlignSpec>()?;
    m.add_class::<PyVertexOptions>()?;
    m.add_class::<PyFitConfig>()?;
    m.add_class::<PySparseLdlt>()?;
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
