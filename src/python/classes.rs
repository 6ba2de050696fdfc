//! The argument classes: a batch of tracks, an alignment spec, vertex options, the
//! fit's options. Each checks its arrays once, when built.

use nalgebra::{Matrix3, Vector3};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::PyValueError;
use numpy::PyArrayMethods;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::alignment::{AlignSpec, VertexOptions, NDOF};
use crate::fit::{FitConfig, Tracks};
use crate::scatterers::{Gradient, TracksFrom};
use crate::vertex::{BeamSpot, MassHypothesis, VertexConfig};

/// The hits of many tracks: track t is hits offsets[t]..offsets[t+1]; p [GeV] (NaN:
/// unknown) and q (0: unknown) per track. Built once, fitted and accumulated many times.
#[pyclass(frozen, name = "TrackBatch", module = "kfalign._core")]
pub struct PyTrackBatch(pub(crate) Tracks);

#[pymethods]
impl PyTrackBatch {
    #[new]
    fn new(plane: PyReadonlyArray1<i64>, m: PyReadonlyArray2<f64>, sigma: PyReadonlyArray2<f64>, offsets: PyReadonlyArray1<i64>, p: PyReadonlyArray1<f64>, q: PyReadonlyArray1<f64>) -> PyResult<Self> {
        let (mv, sv) = (m.as_array(), sigma.as_array());
        if mv.ncols() != 2 || sv.ncols() != 2 {
            return Err(PyValueError::new_err("m and sigma must have shape (N, 2)"));
        }
        // the arrays as they are where contiguous (the Python side makes them so), copies
        // where not
        let flat = |a: numpy::ndarray::ArrayView2<f64>| a.iter().copied().collect::<Vec<f64>>();
        let (m_own, s_own);
        let ms = match m.as_slice() {
            Ok(x) => x,
            Err(_) => {
                m_own = flat(mv);
                &m_own
            }
        };
        let ss = match sigma.as_slice() {
            Ok(x) => x,
            Err(_) => {
                s_own = flat(sv);
                &s_own
            }
        };
        let (pl, off, pv, qv) = (plane.as_array(), offsets.as_array(), p.as_array(), q.as_array());
        let owned = |a: &numpy::ndarray::ArrayView1<i64>| a.as_slice().map_or_else(|| a.to_vec(), |x| x.to_vec());
        let ownf = |a: &numpy::ndarray::ArrayView1<f64>| a.as_slice().map_or_else(|| a.to_vec(), |x| x.to_vec());
        let pl_v;
        let pls = match pl.as_slice() {
            Some(x) => x,
            None => {
                pl_v = owned(&pl);
                &pl_v
            }
        };
        Tracks::new(pls, ms, ss, &owned(&off), &ownf(&pv), &ownf(&qv)).map(PyTrackBatch).map_err(PyValueError::new_err)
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
    /// The batch's columns back as new arrays: (plane, m, sigma, offsets, p, q), as given to
    /// the constructor.
    fn arrays<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let t = &self.0;
        let n = t.hits.len();
        let plane: Vec<i64> = t.hits.iter().map(|h| h.plane as i64).collect();
        let m: Vec<f64> = t.hits.iter().flat_map(|h| h.m).collect();
        let sigma: Vec<f64> = t.hits.iter().flat_map(|h| h.sigma).collect();
        let off: Vec<i64> = t.off.iter().map(|&o| o as i64).collect();
        let two = |v: Vec<f64>| numpy::PyArray1::from_vec(py, v).reshape([n, 2]);
        PyTuple::new(py, [numpy::PyArray1::from_vec(py, plane).into_any(), two(m)?.into_any(), two(sigma)?.into_any(),
                          numpy::PyArray1::from_vec(py, off).into_any(), numpy::PyArray1::from_vec(py, t.p.clone()).into_any(),
                          numpy::PyArray1::from_vec(py, t.q.clone()).into_any()])
    }
}

/// What may move: per plane its alignable (-1: none), per alignable its frame (origin,
/// axes as columns) and the index of each of its NDOF dofs among the n_par free
/// parameters (-1: not free); the gradient's treatment of the scattering.
#[pyclass(frozen, name = "AlignSpec", module = "kfalign._core")]
pub struct PyAlignSpec(pub(crate) AlignSpec);

#[pymethods]
impl PyAlignSpec {
    #[new]
    #[pyo3(signature = (plane_alignable, frame_origin, frame_axes, par_index, n_par, gradient="marginal", tracks_from="upstream"))]
    #[allow(clippy::too_many_arguments)]
    fn new(plane_alignable: PyReadonlyArray1<i32>, frame_origin: PyReadonlyArray2<f64>, frame_axes: PyReadonlyArray3<f64>, par_index: PyReadonlyArray2<i64>, n_par: usize, gradient: &str, tracks_from: &str) -> PyResult<Self> {
        let Some(gradient) = Gradient::from_name(gradient) else {
            return Err(PyValueError::new_err(format!("gradient {gradient:?}: one of {:?} expected", Gradient::NAMES)));
        };
        let Some(tracks_from) = TracksFrom::from_name(tracks_from) else {
            return Err(PyValueError::new_err(format!("tracks_from {tracks_from:?}: one of {:?} expected", TracksFrom::NAMES)));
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
            tracks_from,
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
    #[getter]
    fn tracks_from(&self) -> &'static str {
        self.0.tracks_from.name()
    }
}

/// Vertex options: the vertex chi2/ndf cut (for the accumulation and the export), an
/// optional beam spot (x, y, sigma_x, sigma_y) and mass constraint.
#[pyclass(frozen, name = "VertexOptions", module = "kfalign._core")]
pub struct PyVertexOptions(pub(crate) VertexOptions);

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

/// The track fit's options, one object for every method that fits
/// (`kfalign.fit.FitOptions.core_kwargs` builds it); picklable, for Dask workers.
#[pyclass(name = "FitConfig", module = "kfalign._core", frozen)]
#[derive(Clone)]
pub struct PyFitConfig(pub(crate) FitConfig);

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

