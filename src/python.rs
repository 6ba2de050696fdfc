//! PyO3 bindings: a `Detector` built from arrays, batch fits over tracks in
//! parallel (GIL released), and the full residual covariance of one track.
//! Validation of user input happens in the Python layer, which names files and
//! rows; here we only check shapes and guard against panics.

use nalgebra::{Matrix3, Vector3};
use numpy::ndarray::{Array1, Array2, Array3, ShapeBuilder};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;

use crate::alignment::{accumulate_many, AlignSpec, VertexOptions, NDOF};
use crate::fit::{fit_track, FitConfig, Hit, Status, Workspace};
use crate::geometry::{Bounds, Detector, MeasKind, Plane};
use crate::kalman::Matd;
use crate::sparse_solve::SparseLdlt;
use crate::vertex::{constrained, fit_group, linearised_model, mass_constraint, residual_derivs, track_reference_kinks, BeamSpot, MassHypothesis, TrackRef, VertexConfig};

#[pyclass(frozen, name = "Detector", module = "kfalign._core")]
pub struct PyDetector {
    det: Detector,
}

fn shape_err(what: &str, got: &[usize], want: &str) -> PyErr {
    PyValueError::new_err(format!("{what}: shape {got:?}, expected {want}"))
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
        if self.det.field.is_some() {
            5
        } else {
            4
        }
    }

    #[getter]
    fn n_planes(&self) -> usize {
        self.det.planes.len()
    }

    /// Fit many tracks. Hits of track t are rows offsets[t]..offsets[t+1].
    /// Returns a dict of numpy arrays (see kfalign.fit).
    #[pyo3(signature = (plane, m, sigma, offsets, p, q, fit=None, threads=0, global_cov=false))]
    #[allow(clippy::too_many_arguments)]
    fn fit<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        offsets: PyReadonlyArray1<i64>,
        p: PyReadonlyArray1<f64>,
        q: PyReadonlyArray1<f64>,
        fit: Option<PyRef<'_, PyFitConfig>>,
        threads: usize,
        global_cov: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let hits = self.hits(&plane, &m, &sigma)?;
        let (off, p, q) = track_arrays(&offsets, &p, &q, hits.len())?;
        let nt = off.len() - 1;
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let det = &self.det;
        let d = self.state_dim();
        let nh = hits.len();
        let mut o = FitArrays {
            status: Array1::<i32>::zeros(nt),
            chi2: Array1::<f64>::zeros(nt),
            ndf: Array1::<i32>::zeros(nt),
            niter: Array1::<i32>::zeros(nt),
            z: Array1::<f64>::from_elem(nt, f64::NAN),
            state: Array2::<f64>::from_elem((nt, d), f64::NAN),
            cov: Array3::<f64>::from_elem((nt, d, d), f64::NAN),
            hchk: Array1::<f64>::from_elem(nt, f64::NAN),
            res: Array2::<f64>::from_elem((nh, 2), f64::NAN),
            pull: Array2::<f64>::from_elem((nh, 2), f64::NAN),
            rdiag: Array2::<f64>::from_elem((nh, 2), f64::NAN),
        };
        let sink = FitSink::new(&mut o);
        py.detach(|| -> Result<(), String> {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())?;
            pool.install(|| {
                if det.field.is_some() {
                    run_fit::<5>(det, &hits, &off, &p, &q, &cfg, global_cov, &sink)
                } else {
                    run_fit::<4>(det, &hits, &off, &p, &q, &cfg, global_cov, &sink)
                }
            });
            Ok(())
        })
        .map_err(PyRuntimeError::new_err)?;
        let FitArrays { status, chi2, ndf, niter, z, state, cov, hchk, res, pull, rdiag } = o;
        let dict = PyDict::new(py);
        dict.set_item("status", status.into_pyarray(py))?;
        dict.set_item("chi2", chi2.into_pyarray(py))?;
        dict.set_item("ndf", ndf.into_pyarray(py))?;
        dict.set_item("niter", niter.into_pyarray(py))?;
        dict.set_item("z", z.into_pyarray(py))?;
        dict.set_item("state", state.into_pyarray(py))?;
        dict.set_item("covariance", cov.into_pyarray(py))?;
        dict.set_item("residual", res.into_pyarray(py))?;
        dict.set_item("pull", pull.into_pyarray(py))?;
        dict.set_item("r_diag", rdiag.into_pyarray(py))?;
        if global_cov {
            dict.set_item("hch_trace", hchk.into_pyarray(py))?;
        }
        Ok(dict)
    }

    /// Fit every track and accumulate the alignment normal equations b, M over the
    /// free parameters (see `alignment`). Tracks with chi2/ndf above `max_chi2_ndf`
    /// are not accumulated. Deterministic for any number of threads. sparse: M block-sparse,
    /// returned as the CSR arrays M_indptr, M_indices, M_data of the full symmetric M (each
    /// parameter must then belong to one alignable dof) instead of the dense M.
    #[pyo3(signature = (plane, m, sigma, offsets, p, q, plane_alignable, frame_origin, frame_axes, par_index, n_par, max_chi2_ndf=f64::INFINITY, local=false, fit=None, threads=0, groups=None, vertex_max_chi2_ndf=None, beamspot=None, mother_mass=None, daughter_masses=None, sparse=false, gradient="marginal"))]
    #[allow(clippy::too_many_arguments)]
    fn accumulate<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        offsets: PyReadonlyArray1<i64>,
        p: PyReadonlyArray1<f64>,
        q: PyReadonlyArray1<f64>,
        plane_alignable: PyReadonlyArray1<i32>,
        frame_origin: PyReadonlyArray2<f64>,
        frame_axes: PyReadonlyArray3<f64>,
        par_index: PyReadonlyArray2<i64>,
        n_par: usize,
        max_chi2_ndf: f64,
        local: bool,
        fit: Option<PyRef<'_, PyFitConfig>>,
        threads: usize,
        groups: Option<PyReadonlyArray1<i64>>,
        vertex_max_chi2_ndf: Option<f64>,
        beamspot: Option<(f64, f64, f64, f64)>,
        mother_mass: Option<f64>,
        daughter_masses: Option<Vec<f64>>,
        sparse: bool,
        gradient: &str,
    ) -> PyResult<Bound<'py, PyDict>> {
        let Some(gradient) = crate::scatterers::Gradient::from_name(gradient) else {
            return Err(PyValueError::new_err(format!("gradient {gradient:?}: one of {:?} expected", crate::scatterers::Gradient::NAMES)));
        };
        let hits = self.hits(&plane, &m, &sigma)?;
        let (off, p, q) = track_arrays(&offsets, &p, &q, hits.len())?;
        let nt = off.len() - 1;
        let groups: Vec<usize> = match groups {
            Some(g) => g.as_array().iter().map(|&o| o.max(0) as usize).collect(),
            None => (0..=nt).collect(),
        };
        if groups.first().copied().unwrap_or(0) != 0 || groups.last().copied().unwrap_or(0) != nt || groups.windows(2).any(|w| w[0] >= w[1]) {
            return Err(PyValueError::new_err("groups must rise strictly from 0 to the number of tracks"));
        }
        let vtx = vertex_max_chi2_ndf.map(|cut| VertexOptions { fit: vertex_config(beamspot, mother_mass, daughter_masses), max_chi2_ndf: cut });
        let mut spec = self.align_spec(&plane_alignable, &frame_origin, &frame_axes, &par_index, n_par)?;
        spec.gradient = gradient;
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let det = &self.det;
        let out = py.detach(|| -> Result<_, String> {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())?;
            let res = pool.install(|| {
                let (acc, info, vinfo) = if det.field.is_some() {
                    accumulate_many::<5>(det, &hits, &off, &p, &q, &groups, &cfg, &spec, max_chi2_ndf, local, vtx.as_ref(), sparse)
                } else {
                    accumulate_many::<4>(det, &hits, &off, &p, &q, &groups, &cfg, &spec, max_chi2_ndf, local, vtx.as_ref(), sparse)
                }?;
                let csr = acc.sparse.as_ref().map(|s| s.to_csr());
                Ok::<_, String>((acc, info, vinfo, csr))
            });
            Ok(res)
        });
        let (mut acc, info, vinfo, csr) = out.map_err(PyRuntimeError::new_err)?.map_err(PyValueError::new_err)?;
        let dict = PyDict::new(py);
        dict.set_item("b", Array1::from_vec(std::mem::take(&mut acc.b)).into_pyarray(py))?;
        acc.sparse = None; // the blocks are in the CSR arrays now
        match csr {
            // the full symmetric M as CSR (scipy.sparse.csr_matrix((data, indices, indptr))), int32
            // indices unless the non-zeros exceed them
            Some((indptr, indices, data)) => {
                if indptr.last().copied().unwrap_or(0) <= i32::MAX as i64 {
                    dict.set_item("M_indptr", Array1::from_iter(indptr.iter().map(|&x| x as i32)).into_pyarray(py))?;
                    dict.set_item("M_indices", Array1::from_vec(indices).into_pyarray(py))?;
                } else {
                    dict.set_item("M_indptr", Array1::from_vec(indptr).into_pyarray(py))?;
                    dict.set_item("M_indices", Array1::from_iter(indices.iter().map(|&x| x as i64)).into_pyarray(py))?;
                }
                dict.set_item("M_data", Array1::from_vec(data).into_pyarray(py))?;
            }
            None => {
                dict.set_item("M", Array2::from_shape_vec((n_par, n_par), acc.m).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))?;
            }
        }
        dict.set_item("chi2", acc.chi2)?;
        dict.set_item("ndf", acc.ndf)?;
        dict.set_item("tracks", acc.tracks)?;
        dict.set_item("hits", Array1::from_vec(acc.hits).into_pyarray(py))?;
        dict.set_item("track_status", Array1::from_iter(info.iter().map(|i| i.0)).into_pyarray(py))?;
        dict.set_item("track_chi2", Array1::from_iter(info.iter().map(|i| i.1)).into_pyarray(py))?;
        dict.set_item("track_ndf", Array1::from_iter(info.iter().map(|i| i.2)).into_pyarray(py))?;
        dict.set_item("vertex_status", Array1::from_iter(vinfo.iter().map(|v| v.0)).into_pyarray(py))?;
        dict.set_item("vertex_chi2", Array1::from_iter(vinfo.iter().map(|v| v.1)).into_pyarray(py))?;
        dict.set_item("vertex_ndf", Array1::from_iter(vinfo.iter().map(|v| v.2)).into_pyarray(py))?;
        dict.set_item("vertex_ntracks", Array1::from_iter(vinfo.iter().map(|v| v.3)).into_pyarray(py))?;
        dict.set_item("vertex_position", Array2::from_shape_fn((vinfo.len(), 3), |(i, c)| vinfo[i].4[c]).into_pyarray(py))?;
        Ok(dict)
    }

    /// Fit the tracks of one vertex (hits of track t: offsets[t]..offsets[t+1]), fit their
    /// common vertex, and return the constrained residuals and H C H^T over all their rows
    /// (tracks in order, rows in site order) without refitting the tracks.
    #[pyo3(signature = (plane, m, sigma, offsets, p, q, beamspot=None, mother_mass=None, daughter_masses=None, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn vertex_fit<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        offsets: PyReadonlyArray1<i64>,
        p: PyReadonlyArray1<f64>,
        q: PyReadonlyArray1<f64>,
        beamspot: Option<(f64, f64, f64, f64)>,
        mother_mass: Option<f64>,
        daughter_masses: Option<Vec<f64>>,
        fit: Option<PyRef<'_, PyFitConfig>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let hits = self.hits(&plane, &m, &sigma)?;
        let off: Vec<usize> = offsets.as_array().iter().map(|&o| o as usize).collect();
        let (p, q) = (p.as_array().to_vec(), q.as_array().to_vec());
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let vcfg = vertex_config(beamspot, mother_mass, daughter_masses);
        let dict = PyDict::new(py);
        if self.det.field.is_some() {
            single_vertex::<5>(py, &self.det, &hits, &off, &p, &q, &cfg, &vcfg, &dict)?;
        } else {
            single_vertex::<4>(py, &self.det, &hits, &off, &p, &q, &cfg, &vcfg, &dict)?;
        }
        Ok(dict)
    }

    /// Fit one track and export its linearised model at the solution, for other
    /// tools (Millepede-II records): the transports F_s and offsets b_s
    /// (x_{s+1} = F_s x_s + b_s + w_s), process noise Q_s = cov(w_s), the
    /// measurement rows (h, variance, linearised measurement, residual at the fitted
    /// states, site, hit, coordinate) and, with an alignment spec, the alignment
    /// derivatives of every row (dr/dalpha for the six dofs) and their parameter indices.
    #[pyo3(signature = (plane, m, sigma, p, q, plane_alignable, frame_origin, frame_axes, par_index, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn track_model<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        p: f64,
        q: f64,
        plane_alignable: PyReadonlyArray1<i32>,
        frame_origin: PyReadonlyArray2<f64>,
        frame_axes: PyReadonlyArray3<f64>,
        par_index: PyReadonlyArray2<i64>,
        fit: Option<PyRef<'_, PyFitConfig>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let hits = self.hits(&plane, &m, &sigma)?;
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let n_par = par_index.as_array().iter().map(|&i| i + 1).max().unwrap_or(0).max(0) as usize;
        let spec = self.align_spec(&plane_alignable, &frame_origin, &frame_axes, &par_index, n_par)?;
        let dict = PyDict::new(py);
        if self.det.field.is_some() {
            export_model::<5>(py, &self.det, &hits, p, q, &cfg, &spec, &dict)?;
        } else {
            export_model::<4>(py, &self.det, &hits, p, q, &cfg, &spec, &dict)?;
        }
        Ok(dict)
    }

    /// The linear model of one vertex for Millepede-II records: fit the tracks of the
    /// group (hits of track t: offsets[t]..offsets[t+1]) as `accumulate` does (status 6:
    /// chi2/ndf above `max_chi2_ndf`), export each good track's `track_model` (status 7:
    /// no alignment derivative), fit their common vertex and, per vertex track, the
    /// reference site, F = dp/dx_ref, the material kinks between the reference site and
    /// z0 (G_m, Q_m: p moves by G_m w_m, cov(w_m) = Q_m), the reference state p, the
    /// fitted p' = h(v, q) and its Jacobians dp/dv, dp/dq at the fitted vertex, and with a
    /// mass constraint the gradient of m^2 over theta. vertex_status as in `accumulate`.
    #[pyo3(signature = (plane, m, sigma, offsets, p, q, plane_alignable, frame_origin, frame_axes, par_index, max_chi2_ndf=f64::INFINITY, vertex_max_chi2_ndf=f64::INFINITY, beamspot=None, mother_mass=None, daughter_masses=None, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn vertex_model<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        offsets: PyReadonlyArray1<i64>,
        p: PyReadonlyArray1<f64>,
        q: PyReadonlyArray1<f64>,
        plane_alignable: PyReadonlyArray1<i32>,
        frame_origin: PyReadonlyArray2<f64>,
        frame_axes: PyReadonlyArray3<f64>,
        par_index: PyReadonlyArray2<i64>,
        max_chi2_ndf: f64,
        vertex_max_chi2_ndf: f64,
        beamspot: Option<(f64, f64, f64, f64)>,
        mother_mass: Option<f64>,
        daughter_masses: Option<Vec<f64>>,
        fit: Option<PyRef<'_, PyFitConfig>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let hits = self.hits(&plane, &m, &sigma)?;
        let (off, p, q) = track_arrays(&offsets, &p, &q, hits.len())?;
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let vcfg = vertex_config(beamspot, mother_mass, daughter_masses);
        let n_par = par_index.as_array().iter().map(|&i| i + 1).max().unwrap_or(0).max(0) as usize;
        let spec = self.align_spec(&plane_alignable, &frame_origin, &frame_axes, &par_index, n_par)?;
        let dict = PyDict::new(py);
        if self.det.field.is_some() {
            export_vertex::<5>(py, &self.det, &hits, &off, &p, &q, &cfg, &vcfg, &spec, max_chi2_ndf, vertex_max_chi2_ndf, &dict)?;
        } else {
            export_vertex::<4>(py, &self.det, &hits, &off, &p, &q, &cfg, &vcfg, &spec, max_chi2_ndf, vertex_max_chi2_ndf, &dict)?;
        }
        Ok(dict)
    }

    /// Fit one track and return its full residual covariance R = V - H C H^T over the
    /// measured coordinates, with the hit index and coordinate (0 = u, 1 = v) of each row,
    /// the residuals, and the smoothed states and z of all sites.
    #[pyo3(signature = (plane, m, sigma, p, q, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn track_covariance<'py>(
        &self,
        py: Python<'py>,
        plane: PyReadonlyArray1<i64>,
        m: PyReadonlyArray2<f64>,
        sigma: PyReadonlyArray2<f64>,
        p: f64,
        q: f64,
        fit: Option<PyRef<'_, PyFitConfig>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let hits = self.hits(&plane, &m, &sigma)?;
        let cfg = fit.map(|f| f.0.clone()).unwrap_or_default();
        let dict = PyDict::new(py);
        if self.det.field.is_some() {
            single::<5>(py, &self.det, &hits, p, q, &cfg, &dict)?;
        } else {
            single::<4>(py, &self.det, &hits, p, q, &cfg, &dict)?;
        }
        Ok(dict)
    }
}

/// The track fit's options, one object for every method that fits
/// (`kfalign.fit.FitOptions.core_kwargs` builds it); picklable, for Dask workers.
#[pyclass(name = "FitConfig", module = "kfalign._core", frozen)]
#[derive(Clone)]
pub struct PyFitConfig(FitConfig);

#[pymethods]
impl PyFitConfig {
    /// mass [GeV] for beta in Highland; default_p [GeV] for tracks without p;
    /// seed_sigma: prior widths of the seed (NaN: automatic, see `fit::seed_sigma`).
    #[new]
    #[pyo3(signature = (mass=0.13957, default_p=10.0, max_iter=10, tol_chi2=1e-3, seed_sigma=(f64::NAN, f64::NAN, f64::NAN), material=true))]
    fn new(mass: f64, default_p: f64, max_iter: usize, tol_chi2: f64, seed_sigma: (f64, f64, f64), material: bool) -> Self {
        PyFitConfig(FitConfig { mass, default_p, max_iter, tol_chi2, seed_sigma: [seed_sigma.0, seed_sigma.1, seed_sigma.2], material })
    }
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (f64, f64, usize, f64, (f64, f64, f64), bool))> {
        let c = &slf.get().0;
        let s = c.seed_sigma;
        Ok((slf.get_type().into_any(), (c.mass, c.default_p, c.max_iter, c.tol_chi2, (s[0], s[1], s[2]), c.material)))
    }
    fn __repr__(&self) -> String {
        let c = &self.0;
        format!("FitConfig(mass={}, default_p={}, max_iter={}, tol_chi2={}, seed_sigma={:?}, material={})", c.mass, c.default_p, c.max_iter, c.tol_chi2, c.seed_sigma, c.material)
    }
}

fn vertex_config(beamspot: Option<(f64, f64, f64, f64)>, mother_mass: Option<f64>, daughter_masses: Option<Vec<f64>>) -> VertexConfig {
    VertexConfig {
        beamspot: beamspot.map(|b| BeamSpot { xy: [b.0, b.1], sigma: [b.2, b.3] }),
        mass: mother_mass.map(|mm| MassHypothesis { mother: mm, daughters: daughter_masses.unwrap_or_default() }),
        ..VertexConfig::default()
    }
}

/// Track offsets into the hits (rising from 0 to n_hits) and per-track p, q.
fn track_arrays(offsets: &PyReadonlyArray1<i64>, p: &PyReadonlyArray1<f64>, q: &PyReadonlyArray1<f64>, n_hits: usize) -> PyResult<(Vec<usize>, Vec<f64>, Vec<f64>)> {
    let off: Vec<usize> = offsets.as_array().iter().map(|&o| o.max(0) as usize).collect();
    let (p, q) = (p.as_array().to_vec(), q.as_array().to_vec());
    if off.is_empty() || off[0] != 0 || off[off.len() - 1] != n_hits || off.windows(2).any(|w| w[0] > w[1]) {
        return Err(PyValueError::new_err("offsets must rise from 0 to the number of hits"));
    }
    if p.len() != off.len() - 1 || q.len() != off.len() - 1 {
        return Err(PyValueError::new_err("p and q need one entry per track"));
    }
    Ok((off, p, q))
}

impl PyDetector {
    /// The alignment spec from its arrays, checked against the detector.
    fn align_spec(
        &self,
        plane_alignable: &PyReadonlyArray1<i32>,
        frame_origin: &PyReadonlyArray2<f64>,
        frame_axes: &PyReadonlyArray3<f64>,
        par_index: &PyReadonlyArray2<i64>,
        n_par: usize,
    ) -> PyResult<AlignSpec> {
        let (pa, fo, fa, pi) = (plane_alignable.as_array(), frame_origin.as_array(), frame_axes.as_array(), par_index.as_array());
        let nal = fo.shape()[0];
        if pa.len() != self.det.planes.len() || fo.shape() != [nal, 3] || fa.shape() != [nal, 3, 3] || pi.shape() != [nal, NDOF] {
            return Err(PyValueError::new_err("alignment spec: shapes (P,), (A,3), (A,3,3), (A,6) expected"));
        }
        if pa.iter().any(|&a| a >= nal as i32) || pi.iter().any(|&i| i >= n_par as i64) {
            return Err(PyValueError::new_err("alignment spec: index out of range"));
        }
        Ok(AlignSpec {
            plane_alignable: pa.to_vec(),
            frame_origin: (0..nal).map(|a| Vector3::new(fo[[a, 0]], fo[[a, 1]], fo[[a, 2]])).collect(),
            frame_axes: (0..nal).map(|a| Matrix3::from_fn(|r, c| fa[[a, r, c]])).collect(),
            par_index: (0..nal).map(|a| std::array::from_fn(|k| pi[[a, k]] as i32)).collect(),
            n_par,
            gradient: Default::default(),
        })
    }

    fn hits(&self, plane: &PyReadonlyArray1<i64>, m: &PyReadonlyArray2<f64>, sigma: &PyReadonlyArray2<f64>) -> PyResult<Vec<Hit>> {
        let (pl, m, s) = (plane.as_array(), m.as_array(), sigma.as_array());
        let n = pl.len();
        if m.shape() != [n, 2] || s.shape() != [n, 2] {
            return Err(PyValueError::new_err("m and sigma must have shape (N, 2)"));
        }
        let np = self.det.planes.len() as i64;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            if pl[i] < 0 || pl[i] >= np || self.det.planes[pl[i] as usize].kind.is_none() {
                return Err(PyValueError::new_err(format!("hit {i}: plane index {} is not a measuring plane", pl[i])));
            }
            out.push(Hit { plane: pl[i] as usize, m: [m[[i, 0]], m[[i, 1]]], sigma: [s[[i, 0]], s[[i, 1]]] });
        }
        Ok(out)
    }
}

/// The output arrays of `Detector.fit`, allocated (NaN where a track fails) before
/// the workers write into them.
struct FitArrays {
    status: Array1<i32>,
    chi2: Array1<f64>,
    ndf: Array1<i32>,
    niter: Array1<i32>,
    z: Array1<f64>,
    state: Array2<f64>,
    cov: Array3<f64>,
    hchk: Array1<f64>,
    res: Array2<f64>,
    pull: Array2<f64>,
    rdiag: Array2<f64>,
}

/// Raw views of `FitArrays` (C-contiguous, freshly allocated) for the worker
/// threads: track t writes only row t of the per-track arrays and rows
/// offsets[t]..offsets[t+1] of the per-hit ones, so the writes never overlap.
struct FitSink {
    status: *mut i32,
    chi2: *mut f64,
    ndf: *mut i32,
    niter: *mut i32,
    z: *mut f64,
    state: *mut f64,
    cov: *mut f64,
    hchk: *mut f64,
    res: *mut f64,
    pull: *mut f64,
    rdiag: *mut f64,
}

// SAFETY: see FitSink: disjoint writes per track, and the arrays outlive the workers
// (run_fit returns before they are moved).
unsafe impl Sync for FitSink {}
unsafe impl Send for FitSink {}

impl FitSink {
    fn new(o: &mut FitArrays) -> FitSink {
        fn ptr<T, D: numpy::ndarray::Dimension>(a: &mut numpy::ndarray::Array<T, D>) -> *mut T {
            assert!(a.is_standard_layout());
            a.as_mut_ptr()
        }
        FitSink {
            status: ptr(&mut o.status),
            chi2: ptr(&mut o.chi2),
            ndf: ptr(&mut o.ndf),
            niter: ptr(&mut o.niter),
            z: ptr(&mut o.z),
            state: ptr(&mut o.state),
            cov: ptr(&mut o.cov),
            hchk: ptr(&mut o.hchk),
            res: ptr(&mut o.res),
            pull: ptr(&mut o.pull),
            rdiag: ptr(&mut o.rdiag),
        }
    }
}

/// Residuals, pulls and R_kk of every hit of the fitted track in `ws` into the
/// per-hit arrays from row `h0` (the track's first hit) on.
///
/// SAFETY: rows h0.. of the track's hits are written by this track only.
unsafe fn hit_outputs<const D: usize>(ws: &Workspace<D>, sink: &FitSink, h0: usize) {
    for (s, site) in ws.sites.iter().enumerate() {
        if site.hit < 0 {
            continue;
        }
        let (a, b) = ws.chain.site_rows[s];
        for (c, row) in (a..b).enumerate() {
            let (r, rkk) = ws.residual(row as usize, s);
            let v = ws.chain.rows[row as usize].v;
            let k = (h0 + site.hit as usize) * 2 + c;
            *sink.res.add(k) = r;
            // a coordinate that the track alone determines has R_kk ~ 0 and no pull
            *sink.pull.add(k) = if rkk > 1e-12 * v { r / rkk.sqrt() } else { 0.0 };
            *sink.rdiag.add(k) = rkk.max(0.0);
        }
    }
}

/// Fit every track, the results written by the worker threads straight into the
/// output arrays (no per-track allocation, no copies).
#[allow(clippy::too_many_arguments)]
fn run_fit<const D: usize>(det: &Detector, hits: &[Hit], off: &[usize], p: &[f64], q: &[f64], cfg: &FitConfig, global: bool, sink: &FitSink) {
    let nt = off.len() - 1;
    (0..nt).into_par_iter().with_min_len(64).for_each_init(Workspace::<D>::default, |ws, t| {
        let th = &hits[off[t]..off[t + 1]];
        let res = fit_track::<D>(det, th, p[t], q[t], cfg, ws);
        // SAFETY: index t (and t's rows of state, cov and of the hits) belongs to this
        // track alone; the arrays have nt (hits: off[nt]) rows of the sizes used here.
        unsafe {
            *sink.status.add(t) = res.status as i32;
            *sink.chi2.add(t) = res.chi2;
            *sink.ndf.add(t) = res.ndf;
            *sink.niter.add(t) = res.niter as i32;
            if matches!(res.status, Status::Ok | Status::NotConverged) {
                *sink.z.add(t) = ws.sites[0].z;
                let c0 = ws.state_covariance(0);
                for i in 0..D {
                    *sink.state.add(t * D + i) = ws.sm.x[0][i];
                    for j in 0..D {
                        *sink.cov.add((t * D + i) * D + j) = c0[(i, j)];
                    }
                }
                hit_outputs(ws, sink, off[t]);
                if global {
                    ws.compute_hch();
                    let nr = ws.chain.rows.len();
                    *sink.hchk.add(t) = (0..nr).map(|k| ws.hch[k * nr + k]).sum();
                }
            }
        }
    });
}

#[allow(clippy::too_many_arguments)]
fn export_model<const D: usize>(py: Python<'_>, det: &Detector, hits: &[Hit], p: f64, q: f64, cfg: &FitConfig, spec: &AlignSpec, dict: &Bound<'_, PyDict>) -> PyResult<()> {
    let mut ws = Workspace::<D>::default();
    let res = fit_track::<D>(det, hits, p, q, cfg, &mut ws);
    dict.set_item("status", res.status as i32)?;
    dict.set_item("chi2", res.chi2)?;
    dict.set_item("ndf", res.ndf)?;
    if res.status != Status::Ok {
        return Ok(());
    }
    if !export_fitted(py, det, &ws, spec, dict)? {
        return Err(PyValueError::new_err("track parallel to a plane"));
    }
    Ok(())
}

/// The linearised model of the fitted track in `ws` into `dict` (see `track_model`);
/// false (dict partly filled) when an alignment derivative cannot be formed.
fn export_fitted<const D: usize>(py: Python<'_>, det: &Detector, ws: &Workspace<D>, spec: &AlignSpec, dict: &Bound<'_, PyDict>) -> PyResult<bool> {
    let n = ws.sites.len();
    let nr = ws.chain.rows.len();
    dict.set_item("site_z", Array1::from_iter(ws.sites.iter().map(|s| s.z)).into_pyarray(py))?;
    dict.set_item("site_plane", Array1::from_iter(ws.sites.iter().map(|s| s.plane as i64)).into_pyarray(py))?;
    dict.set_item("states", Array2::from_shape_fn((n, D), |(s, i)| ws.sm.x[s][i]).into_pyarray(py))?;
    let tr: Vec<_> = (0..n.saturating_sub(1)).map(|s| ws.chain.transport(s)).collect();
    dict.set_item("F", Array3::from_shape_fn((n.saturating_sub(1), D, D), |(s, i, j)| tr[s].0[(i, j)]).into_pyarray(py))?;
    dict.set_item("Q", Array3::from_shape_fn((n.saturating_sub(1), D, D), |(s, i, j)| tr[s].1[(i, j)]).into_pyarray(py))?;
    // the affine part of the transports: x_{s+1} = F_s x_s + b_s + w_s
    dict.set_item("b", Array2::from_shape_fn((n.saturating_sub(1), D), |(s, i)| ws.chain.b[s][i]).into_pyarray(py))?;
    let sites = ws.row_sites();
    let mut h = Array2::<f64>::zeros((nr, D));
    let mut var = Array1::<f64>::zeros(nr);
    let mut mlin = Array1::<f64>::zeros(nr);
    let mut resid = Array1::<f64>::zeros(nr);
    let mut row_hit = Array1::<i64>::zeros(nr);
    let mut row_coord = Array1::<i64>::zeros(nr);
    let mut dal = Array2::<f64>::zeros((nr, NDOF));
    let mut dal_idx = Array2::<i64>::from_elem((nr, NDOF), -1);
    for (s, site) in ws.sites.iter().enumerate() {
        let (a, b) = ws.chain.site_rows[s];
        let mut dd = [[0.0; NDOF]; 2];
        let al = spec.plane_alignable[site.plane];
        let pl = &det.planes[site.plane];
        if al >= 0 && a < b {
            let x = ws.sm.x[s];
            if crate::alignment::derivative(pl, pl.kind.unwrap(), [x[0], x[1], x[2], x[3]], site.z, &spec.frame_origin[al as usize], &spec.frame_axes[al as usize], &mut dd)
                .is_none()
            {
                return Ok(false);
            }
        }
        for (c, row) in (a..b).enumerate() {
            let r = row as usize;
            for i in 0..D {
                h[[r, i]] = ws.chain.rows[r].h[i];
            }
            var[r] = ws.chain.rows[r].v;
            mlin[r] = ws.chain.rows[r].m;
            resid[r] = ws.residual(r, sites[r]).0;
            row_hit[r] = site.hit as i64;
            row_coord[r] = c as i64;
            if al >= 0 {
                for k in 0..NDOF {
                    dal[[r, k]] = dd[c][k];
                    dal_idx[[r, k]] = spec.par_index[al as usize][k] as i64;
                }
            }
        }
    }
    dict.set_item("row_site", Array1::from_iter(sites.iter().map(|&s| s as i64)).into_pyarray(py))?;
    dict.set_item("h", h.into_pyarray(py))?;
    dict.set_item("V", var.into_pyarray(py))?;
    dict.set_item("m_lin", mlin.into_pyarray(py))?;
    dict.set_item("residual", resid.into_pyarray(py))?;
    dict.set_item("row_hit", row_hit.into_pyarray(py))?;
    dict.set_item("row_coord", row_coord.into_pyarray(py))?;
    dict.set_item("dalpha", dal.into_pyarray(py))?;
    dict.set_item("dalpha_index", dal_idx.into_pyarray(py))?;
    Ok(true)
}


/// See `PyDetector::vertex_model`: the same track and vertex selection as
/// `alignment::accumulate_many` for one group.
#[allow(clippy::too_many_arguments)]
fn export_vertex<const D: usize>(
    py: Python<'_>,
    det: &Detector,
    hits: &[Hit],
    off: &[usize],
    p: &[f64],
    q: &[f64],
    cfg: &FitConfig,
    vcfg: &VertexConfig,
    spec: &AlignSpec,
    max_chi2_ndf: f64,
    vertex_max_chi2_ndf: f64,
    dict: &Bound<'_, PyDict>,
) -> PyResult<()> {
    let nt = off.len() - 1;
    let tracks = PyList::empty(py);
    let mut wss: Vec<Workspace<D>> = Vec::new();
    let mut good: Vec<usize> = Vec::new();
    for t in 0..nt {
        let mut ws = Workspace::<D>::default();
        let res = fit_track::<D>(det, &hits[off[t]..off[t + 1]], p[t], q[t], cfg, &mut ws);
        let d = PyDict::new(py);
        let mut status = res.status as i32;
        if res.status == Status::Ok {
            if res.ndf > 0 && res.chi2 / res.ndf as f64 > max_chi2_ndf {
                status = 6;
            } else {
                if !export_fitted(py, det, &ws, spec, &d)? {
                    status = 7; // still in the vertex fit, as in the accumulation
                }
                good.push(t);
                wss.push(ws);
            }
        }
        d.set_item("status", status)?;
        d.set_item("chi2", res.chi2)?;
        d.set_item("ndf", res.ndf)?;
        tracks.append(d)?;
    }
    dict.set_item("tracks", tracks)?;
    dict.set_item("vertex_tracks", Array1::from_iter(good.iter().map(|&t| t as i64)).into_pyarray(py))?;
    let set_status = |st: i32, chi2: f64, ndf: i32, v: [f64; 3]| -> PyResult<()> {
        dict.set_item("vertex_status", st)?;
        dict.set_item("vertex_chi2", chi2)?;
        dict.set_item("vertex_ndf", ndf)?;
        dict.set_item("vertex_position", Array1::from_vec(v.to_vec()).into_pyarray(py))
    };
    if good.len() < 2 {
        return set_status(3, f64::NAN, 0, [f64::NAN; 3]);
    }
    let pg: Vec<f64> = good.iter().map(|&t| p[t]).collect();
    let Some((vf, refs)) = fit_group(det, &wss, &pg, cfg, vcfg) else {
        return set_status(1, f64::NAN, 0, [f64::NAN; 3]);
    };
    let v = [vf.theta[0], vf.theta[1], vf.theta[2]];
    if vf.ndf > 0 && vf.chi2 / vf.ndf as f64 > vertex_max_chi2_ndf {
        return set_status(2, vf.chi2, vf.ndf, v);
    }
    if refs.iter().any(|r| residual_derivs(r).is_none()) {
        return set_status(1, vf.chi2, vf.ndf, v);
    }
    set_status(0, vf.chi2, vf.ndf, v)?;
    // the references again at the final z0 (the same extrapolation), with their kinks
    let krefs: Vec<TrackRef<D>> = wss
        .iter()
        .zip(&pg)
        .map(|(ws, &pt)| track_reference_kinks(det, ws, vf.z0, pt, cfg))
        .collect::<Option<_>>()
        .ok_or_else(|| PyRuntimeError::new_err("vertex reference extrapolation failed"))?;
    let nv = krefs.len();
    let k = D - 2;
    let m = vf.theta.len();
    let mut jv = Array3::<f64>::zeros((nv, D, 3));
    let mut jq = Array3::<f64>::zeros((nv, D, k));
    let mut pnew = Array2::<f64>::zeros((nv, D));
    for i in 0..nv {
        let (pi, a, b) = linearised_model::<D>(&vf.theta, i, vf.z0);
        for r in 0..D {
            pnew[[i, r]] = pi[r];
            for c in 0..3 {
                jv[[i, r, c]] = a[(r, c)];
            }
            for c in 0..k {
                jq[[i, r, c]] = b[(r, c)];
            }
        }
    }
    let kink_track: Vec<i64> = krefs.iter().enumerate().flat_map(|(i, r)| std::iter::repeat_n(i as i64, r.kinks.len())).collect();
    let kinks: Vec<&(Matd<D>, Matd<D>)> = krefs.iter().flat_map(|r| r.kinks.iter()).collect();
    let nk = kinks.len();
    dict.set_item("z0", vf.z0)?;
    dict.set_item("theta", Array1::from_iter(vf.theta.iter().copied()).into_pyarray(py))?;
    dict.set_item("theta_cov", Array2::from_shape_fn((m, m), |(a, b)| vf.cov[(a, b)]).into_pyarray(py))?;
    dict.set_item("ref_site", Array1::from_iter(krefs.iter().map(|r| r.site as i64)).into_pyarray(py))?;
    dict.set_item("ref_p", Array2::from_shape_fn((nv, D), |(i, c)| krefs[i].p[c]).into_pyarray(py))?;
    dict.set_item("ref_cov", Array3::from_shape_fn((nv, D, D), |(i, a, c)| krefs[i].cin[(a, c)]).into_pyarray(py))?;
    dict.set_item("F_tot", Array3::from_shape_fn((nv, D, D), |(i, a, c)| krefs[i].f_tot[(a, c)]).into_pyarray(py))?;
    dict.set_item("p_new", pnew.into_pyarray(py))?;
    dict.set_item("dp_dv", jv.into_pyarray(py))?;
    dict.set_item("dp_dq", jq.into_pyarray(py))?;
    dict.set_item("kink_track", Array1::from_vec(kink_track).into_pyarray(py))?;
    dict.set_item("kink_G", Array3::from_shape_fn((nk, D, D), |(i, a, c)| kinks[i].0[(a, c)]).into_pyarray(py))?;
    dict.set_item("kink_Q", Array3::from_shape_fn((nk, D, D), |(i, a, c)| kinks[i].1[(a, c)]).into_pyarray(py))?;
    if let Some(mh) = &vcfg.mass {
        let (m2, g) = mass_constraint(&vf.theta, &mh.daughters);
        dict.set_item("mass2", m2)?;
        dict.set_item("mass_gradient", Array1::from_iter(g.iter().copied()).into_pyarray(py))?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn single_vertex<const D: usize>(py: Python<'_>, det: &Detector, hits: &[Hit], off: &[usize], p: &[f64], q: &[f64], cfg: &FitConfig, vcfg: &VertexConfig, dict: &Bound<'_, PyDict>) -> PyResult<()> {
    let nt = off.len().saturating_sub(1);
    let mut wss: Vec<Workspace<D>> = Vec::with_capacity(nt);
    let mut chi2 = Vec::with_capacity(nt);
    for t in 0..nt {
        let mut ws = Workspace::<D>::default();
        let r = fit_track::<D>(det, &hits[off[t]..off[t + 1]], p[t], q[t], cfg, &mut ws);
        if r.status != Status::Ok {
            return Err(PyValueError::new_err(format!("track {t} failed: {:?}", r.status)));
        }
        chi2.push(r.chi2);
        wss.push(ws);
    }
    let (vf, refs) = fit_group(det, &wss, p, cfg, vcfg).ok_or_else(|| PyValueError::new_err("vertex fit failed"))?;
    let (r, h, _offs) = constrained(&mut wss, &refs, &vf).ok_or_else(|| PyValueError::new_err("vertex update failed"))?;
    let nr = r.len();
    let mut row_track = Vec::with_capacity(nr);
    let mut row_hit = Vec::with_capacity(nr);
    let mut row_coord = Vec::with_capacity(nr);
    let mut var = Vec::with_capacity(nr);
    for (t, ws) in wss.iter().enumerate() {
        for (s, site) in ws.sites.iter().enumerate() {
            let (a, b) = ws.chain.site_rows[s];
            for (c, row) in (a..b).enumerate() {
                row_track.push(t as i64);
                row_hit.push((off[t] + site.hit as usize) as i64);
                row_coord.push(c as i64);
                var.push(ws.chain.rows[row as usize].v);
            }
        }
    }
    dict.set_item("residual", Array1::from_vec(r).into_pyarray(py))?;
    dict.set_item("HCH", Array2::from_shape_fn((nr, nr), |(a, b)| h[(a, b)]).into_pyarray(py))?;
    dict.set_item("V", Array1::from_vec(var).into_pyarray(py))?;
    dict.set_item("row_track", Array1::from_vec(row_track).into_pyarray(py))?;
    dict.set_item("row_hit", Array1::from_vec(row_hit).into_pyarray(py))?;
    dict.set_item("row_coord", Array1::from_vec(row_coord).into_pyarray(py))?;
    dict.set_item("chi2_tracks", Array1::from_vec(chi2).into_pyarray(py))?;
    dict.set_item("chi2_vertex", vf.chi2)?;
    dict.set_item("ndf_vertex", vf.ndf)?;
    dict.set_item("vertex", Array1::from_vec(vec![vf.theta[0], vf.theta[1], vf.theta[2]]).into_pyarray(py))?;
    dict.set_item("theta", Array1::from_vec(vf.theta.iter().copied().collect()).into_pyarray(py))?;
    let m = vf.theta.len();
    dict.set_item("theta_cov", Array2::from_shape_fn((m, m), |(a, b)| vf.cov[(a, b)]).into_pyarray(py))?;
    dict.set_item("z0", vf.z0)?;
    dict.set_item("outer_iterations", vf.outer_iterations)?;
    // the vertex fit's inputs: each track's reference state at z0 and its covariance
    dict.set_item("ref_p", Array2::from_shape_fn((refs.len(), D), |(i, c)| refs[i].p[c]).into_pyarray(py))?;
    dict.set_item("ref_cov", Array3::from_shape_fn((refs.len(), D, D), |(i, a, c)| refs[i].cin[(a, c)]).into_pyarray(py))?;
    dict.set_item("p_new", Array2::from_shape_fn((refs.len(), D), |(i, c)| vf.p_new[i][c]).into_pyarray(py))?;
    Ok(())
}

fn single<const D: usize>(py: Python<'_>, det: &Detector, hits: &[Hit], p: f64, q: f64, cfg: &FitConfig, dict: &Bound<'_, PyDict>) -> PyResult<()> {
    let mut ws = Workspace::<D>::default();
    let res = fit_track::<D>(det, hits, p, q, cfg, &mut ws);
    dict.set_item("status", res.status as i32)?;
    dict.set_item("chi2", res.chi2)?;
    dict.set_item("ndf", res.ndf)?;
    if !matches!(res.status, Status::Ok | Status::NotConverged) {
        return Ok(());
    }
    ws.compute_hch();
    let nr = ws.chain.rows.len();
    let mut r = Array2::<f64>::zeros((nr, nr));
    let mut row_hit = Array1::<i64>::from_elem(nr, -1);
    let mut row_coord = Array1::<i64>::zeros(nr);
    let mut resid = Array1::<f64>::zeros(nr);
    let sites = ws.row_sites();
    for (s, site) in ws.sites.iter().enumerate() {
        let (a, b) = ws.chain.site_rows[s];
        for (c, row) in (a..b).enumerate() {
            row_hit[row as usize] = site.hit as i64;
            row_coord[row as usize] = c as i64;
        }
    }
    for a in 0..nr {
        resid[a] = ws.residual(a, sites[a]).0;
        for b in 0..nr {
            let v = if a == b { ws.chain.rows[a].v } else { 0.0 };
            r[[a, b]] = v - ws.hch[a * nr + b];
        }
    }
    let n = ws.sites.len();
    let mut states = Array2::<f64>::zeros((n, D));
    let mut z = Array1::<f64>::zeros(n);
    let mut plane = Array1::<i64>::zeros(n);
    for s in 0..n {
        z[s] = ws.sites[s].z;
        plane[s] = ws.sites[s].plane as i64;
        for i in 0..D {
            states[[s, i]] = ws.sm.x[s][i];
        }
    }
    dict.set_item("R", r.into_pyarray(py))?;
    dict.set_item("row_hit", row_hit.into_pyarray(py))?;
    dict.set_item("row_coord", row_coord.into_pyarray(py))?;
    dict.set_item("residual", resid.into_pyarray(py))?;
    dict.set_item("site_states", states.into_pyarray(py))?;
    dict.set_item("site_z", z.into_pyarray(py))?;
    dict.set_item("site_plane", plane.into_pyarray(py))?;
    Ok(())
}

/// Sparse LDL^T of a symmetric (indefinite) matrix, held for many solves (see sparse_solve.rs).
#[pyclass(name = "SparseLdlt", module = "kfalign._core")]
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
    /// Ordering: AMD (faer) by default; n_last > 0: AMD on the leading n - n_last rows and
    /// the last n_last (the constraints) eliminated last; perm: a given permutation
    /// (perm[k] = the original index of the factor's row k).
    #[new]
    #[pyo3(signature = (n, indptr, indices, data, signs, eps, delta, threads = 1, n_last = 0, perm = None, amd_dense = None))]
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
        n_last: usize,
        perm: Option<PyReadonlyArray1<i64>>,
        amd_dense: Option<f64>,
    ) -> PyResult<Self> {
        // the lower triangle straight from the arrays: no copy of the full matrix
        let (cp, ri, v) = SparseLdlt::lower_from_full_i64(n, indptr.as_slice()?, indices.as_slice()?, data.as_slice()?)
            .map_err(PyValueError::new_err)?;
        let sg = signs.as_slice()?.to_vec();
        let ord = ordering_arg(perm, n_last, amd_dense)?;
        let inner = py
            .detach(move || SparseLdlt::factorize_lower(n, cp, ri, v, &sg, eps, delta, threads, ord))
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

    /// Entries (rows[k], cols[k]) of K^-1 (of the matrix as factorised: regularised pivots
    /// included) by selected inversion of the factor (src/selinv.rs), NaN where an entry is
    /// off the factor's pattern (every entry of K's pattern is on it). The first call
    /// replaces the factor by the inverse in place: `solve` is refused afterwards.
    fn inverse_entries<'py>(
        &mut self,
        py: Python<'py>,
        rows: PyReadonlyArray1<i64>,
        cols: PyReadonlyArray1<i64>,
    ) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
        let r = usize_vec(rows.as_slice()?, "rows")?;
        let c = usize_vec(cols.as_slice()?, "cols")?;
        let inner = &mut self.inner;
        let v = py
            .detach(move || {
                inner.selected_inversion()?;
                inner.inverse_entries(&r, &c)
            })
            .map_err(PyValueError::new_err)?;
        Ok(Array1::from_vec(v).into_pyarray(py))
    }

    /// the fill-reducing permutation: perm[k] is the original index of the factor's row k
    #[getter]
    fn perm<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<i64>> {
        Array1::from_vec(self.inner.perm_fwd().into_iter().map(|v| v as i64).collect()).into_pyarray(py)
    }

    /// seconds spent on (ordering + symbolic analysis, numeric factorisation)
    #[getter]
    fn timings(&self) -> (f64, f64) {
        self.inner.timings()
    }

    /// whether the factor has been replaced by the selected inverse
    #[getter]
    fn inverted(&self) -> bool {
        self.inner.is_inverted()
    }
}

/// The ordering of SparseLdlt: perm given, or AMD (amd_dense: its dense-row threshold, rows
/// of degree above amd_dense * sqrt(n) ordered last; faer's default 10) with the last n_last
/// rows after the others.
fn ordering_arg(perm: Option<PyReadonlyArray1<i64>>, n_last: usize, amd_dense: Option<f64>) -> PyResult<crate::sparse_solve::Ordering> {
    use crate::sparse_solve::Ordering;
    Ok(match (perm, n_last, amd_dense) {
        (Some(_), _, Some(_)) => return Err(PyValueError::new_err("give perm or amd_dense, not both")),
        (Some(p), 0, None) => Ordering::Custom(usize_vec(p.as_slice()?, "perm")?),
        (Some(_), _, None) => return Err(PyValueError::new_err("give perm or n_last, not both")),
        (None, 0, None) => Ordering::Amd,
        (None, k, None) => Ordering::AmdLast(k),
        (None, k, Some(d)) => Ordering::AmdLastDense(k, d),
    })
}

/// The number of values the sparse LDL^T factor of the symmetric matrix (full CSC pattern:
/// indptr, indices) would hold with the ordering SparseLdlt would use (n_last, perm as
/// there): the ordering and symbolic analysis alone, a memory estimate before factorising.
/// Returns (factor values, flops of the supernodal factorisation).
#[pyfunction]
#[pyo3(signature = (n, indptr, indices, n_last = 0, perm = None, amd_dense = None))]
fn sparse_ldlt_factor_values(
    py: Python<'_>,
    n: usize,
    indptr: PyReadonlyArray1<i64>,
    indices: PyReadonlyArray1<i64>,
    n_last: usize,
    perm: Option<PyReadonlyArray1<i64>>,
    amd_dense: Option<f64>,
) -> PyResult<(usize, f64)> {
    let ip = indptr.as_slice()?;
    let ind = indices.as_slice()?;
    let zeros = vec![0.0; ind.len()];
    let (cp, ri, _) = SparseLdlt::lower_from_full_i64(n, ip, ind, &zeros).map_err(PyValueError::new_err)?;
    drop(zeros);
    let ord = ordering_arg(perm, n_last, amd_dense)?;
    py.detach(move || crate::sparse_solve::factor_values(n, &cp, &ri, ord)).map_err(PyValueError::new_err)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyDetector>()?;
    m.add_class::<PyFitConfig>()?;
    m.add_class::<PySparseLdlt>()?;
    m.add_function(wrap_pyfunction!(sparse_ldlt_factor_values, m)?)?;
    m.add("STATUS_NAMES", vec!["ok", "too few measurements", "not converged", "numerical failure", "seed failed", "track parallel to a plane", "outlier", "no derivative"])?;
    Ok(())
}
