//! `Detector`: the planes and the field, and the methods that fit, accumulate and
//! export, each one call into the core (`batch`, `alignment`) and the conversion of
//! its plain result into numpy arrays.

use nalgebra::{Matrix3, Vector3};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use super::classes::{PyAlignSpec, PyFitConfig, PyTrackBatch, PyVertexOptions};
use super::{a1, a2, a3, run, shape_err, PyDetector};
use crate::alignment::{accumulate_many, AlignSpec, TrackOutcome, VertexOptions, VertexOutcome, NDOF};
use crate::batch::{self, FitOutput, TrackModel};
use crate::by_state_dim;
use crate::fit::{FitConfig, Tracks};
use crate::geometry::{Bounds, Detector, MeasKind, Plane};
use crate::vertex::VertexConfig;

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

/// Group offsets into the nt tracks (None: one group per track), rising strictly from 0
/// to nt.
fn checked_groups(groups: Option<&PyReadonlyArray1<i64>>, nt: usize) -> PyResult<Vec<usize>> {
    let groups: Vec<usize> = match groups {
        Some(g) => g.as_array().iter().map(|&o| o.max(0) as usize).collect(),
        None => (0..=nt).collect(),
    };
    if groups.first().copied().unwrap_or(0) != 0 || groups.last().copied().unwrap_or(0) != nt || groups.windows(2).any(|w| w[0] >= w[1]) {
        return Err(PyValueError::new_err("groups must rise strictly from 0 to the number of tracks"));
    }
    Ok(groups)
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
    /// full symmetric M (each parameter must then belong to one alignable dof), without the
    /// off-diagonal entries below 1e-14 sqrt(M_ii M_jj), which are rounding noise.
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
        let groups = checked_groups(groups.as_ref(), tr.len())?;
        let vtx = vertex.as_ref().map(|v| &v.0);
        let det = &self.det;
        let (mut acc, info, vinfo, csr) = run(py, threads, || {
            let (mut acc, info, vinfo) = by_state_dim!(det, accumulate_many(det, tr, &groups, &cfg, spec, max_chi2_ndf, local, vtx, sparse))?;
            // the block store freed once the CSR arrays are written (a lower peak)
            let csr = acc.sparse.take().map(|s| s.to_csr());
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
    /// NDOF dofs) and their parameter indices; unless the spec's gradient is fixed, per
    /// kink that moves with its sensor (theory 8.1) kink_site, kink_index and kink_dz
    /// (the parameters that move it and dz/dalpha, -1 / 0 padded to NDOF) and kink_kappa
    /// (per row, the refitted residual's response per unit dz). ValueError: no alignment
    /// derivative.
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

    /// The Millepede-II record of the batch's tracks as one vertex (`mille.vertex_record`
    /// built here, at the minimum of its model): the vertex outcome, per track its
    /// outcome, chi2, ndf and the planes of its measured sites; for an accepted vertex
    /// whose tracks all have derivatives, the record's interleaved `reals` and `ints`
    /// (rounded to float32 unless `double`) and its chi2, and with `check` the largest
    /// correction pede's local fit would make to it (`local_correction`, ~0: a test's
    /// check, a local solve). `beamspot`: (x, y, W00, W01, W10, W11), W^T W = cov^-1.
    #[pyo3(signature = (batch, spec, vertex, max_chi2_ndf, beamspot=None, double=false, check=false, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn vertex_record<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, spec: PyRef<'_, PyAlignSpec>, vertex: PyRef<'_, PyVertexOptions>, max_chi2_ndf: f64, beamspot: Option<[f64; 6]>, double: bool, check: bool, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let (tr, spec) = (self.checked(&batch, &cfg)?, self.checked_spec(&spec)?);
        let (det, vo) = (&self.det, &vertex.0);
        let bs = beamspot.map(|b| ([b[0], b[1]], [[b[2], b[3]], [b[4], b[5]]]));
        let (vr, rec) = run(py, 1, || {
            let vr = by_state_dim!(det, vertex_record_of(det, tr, 0, tr.len(), &cfg, vo, spec, max_chi2_ndf, bs));
            let rec = vr.record.as_ref().ok().map(|r| (r.rows.encoded(double, &r.label), r.rows.chi2, if check { r.local_correction() } else { None }));
            (vr, rec)
        })?;
        let dict = PyDict::new(py);
        let (st, chi2, ndf, _, _) = vr.outcome;
        dict.set_item("vertex_status", st as i32)?;
        dict.set_item("vertex_chi2", chi2)?;
        dict.set_item("vertex_ndf", ndf)?;
        dict.set_item("vertex_tracks", a1(py, vr.vertex_tracks))?;
        let (mut status, mut tchi2, mut tndf, mut planes, mut offsets) = (vec![], vec![], vec![], vec![], vec![0i64]);
        for (info, pl) in vr.tracks.iter().zip(vr.planes) {
            status.push(info.0 as i32);
            tchi2.push(info.1);
            tndf.push(info.2);
            planes.extend(pl);
            offsets.push(planes.len() as i64);
        }
        dict.set_item("track_status", a1(py, status))?;
        dict.set_item("track_chi2", a1(py, tchi2))?;
        dict.set_item("track_ndf", a1(py, tndf))?;
        dict.set_item("track_planes", a1(py, planes))?;
        dict.set_item("track_planes_offsets", a1(py, offsets))?;
        dict.set_item("has_derivatives", vr.has_derivatives)?;
        if let Some(((reals, ints), c2, corr)) = rec {
            dict.set_item("reals", a1(py, reals))?;
            dict.set_item("ints", a1(py, ints))?;
            dict.set_item("record_chi2", c2)?;
            if check {
                dict.set_item("local_correction", corr.unwrap_or(f64::NAN))?;
            }
        }
        Ok(dict)
    }

    /// The Millepede-II records of every vertex candidate at once (`vertex_record` per
    /// group of two or more tracks; `groups`: offsets into the tracks), in parallel: per
    /// group `vertex_status`, `vertex_chi2`, `vertex_ndf`, `has_record`, `not_finite`
    /// (a record with a non-finite number, not kept), `has_derivatives`, `measurements`
    /// and the record's bytes as pede reads them, `bytes[bytes_offsets[g]:bytes_offsets[g + 1]]`;
    /// per track `track_status`, `track_chi2`, `track_ndf`, `in_vertex` and its measured
    /// planes (`track_planes`, `track_planes_offsets`). A group of one track has no record.
    #[pyo3(signature = (batch, groups, spec, vertex, max_chi2_ndf, beamspot=None, double=false, threads=1, fit=None))]
    #[allow(clippy::too_many_arguments)]
    fn vertex_records<'py>(&self, py: Python<'py>, batch: PyRef<'_, PyTrackBatch>, groups: PyReadonlyArray1<i64>, spec: PyRef<'_, PyAlignSpec>, vertex: PyRef<'_, PyVertexOptions>, max_chi2_ndf: f64, beamspot: Option<[f64; 6]>, double: bool, threads: usize, fit: Option<PyRef<'_, PyFitConfig>>) -> PyResult<Bound<'py, PyDict>> {
        let cfg = cfg_of(fit);
        let (tr, spec) = (self.checked(&batch, &cfg)?, self.checked_spec(&spec)?);
        let groups = checked_groups(Some(&groups), tr.len())?;
        let (det, vo) = (&self.det, &vertex.0);
        let bs = beamspot.map(|b| ([b[0], b[1]], [[b[2], b[3]], [b[4], b[5]]]));
        let r = run(py, threads, || by_state_dim!(det, vertex_records_of(det, tr, &groups, &cfg, vo, spec, max_chi2_ndf, bs, double, rayon::current_num_threads())))?;
        let dict = PyDict::new(py);
        dict.set_item("vertex_status", a1(py, r.vertex.iter().map(|v| v.0 as i32).collect()))?;
        dict.set_item("vertex_chi2", a1(py, r.vertex.iter().map(|v| v.1).collect()))?;
        dict.set_item("vertex_ndf", a1(py, r.vertex.iter().map(|v| v.2).collect()))?;
        dict.set_item("has_record", a1(py, r.has_record))?;
        dict.set_item("not_finite", a1(py, r.not_finite))?;
        dict.set_item("has_derivatives", a1(py, r.has_derivatives))?;
        dict.set_item("measurements", a1(py, r.measurements))?;
        dict.set_item("bytes", a1(py, r.bytes))?;
        dict.set_item("bytes_offsets", a1(py, r.byte_offsets))?;
        dict.set_item("track_status", a1(py, r.tracks.iter().map(|t| t.0 as i32).collect()))?;
        dict.set_item("track_chi2", a1(py, r.tracks.iter().map(|t| t.1).collect()))?;
        dict.set_item("track_ndf", a1(py, r.tracks.iter().map(|t| t.2).collect()))?;
        dict.set_item("in_vertex", a1(py, r.in_vertex))?;
        dict.set_item("track_planes", a1(py, r.planes))?;
        dict.set_item("track_planes_offsets", a1(py, r.plane_offsets))?;
        Ok(dict)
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
#[allow(clippy::too_many_arguments)]
fn vertex_record_of<const D: usize>(det: &Detector, tr: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, cut: f64, bs: Option<crate::mille::BeamSpotW>) -> batch::VertexRecordOut {
    batch::vertex_record::<D>(det, tr, t0, t1, cfg, vo, spec, cut, bs)
}
#[allow(clippy::too_many_arguments)]
fn vertex_records_of<const D: usize>(det: &Detector, tr: &Tracks, groups: &[usize], cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, cut: f64, bs: Option<crate::mille::BeamSpotW>, double: bool, threads: usize) -> batch::VertexRecords {
    batch::vertex_records::<D>(det, tr, groups, cfg, vo, spec, cut, bs, double, threads)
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
    let nk = m.kink_site.len();
    dict.set_item("kink_site", a1(py, m.kink_site))?;
    dict.set_item("kink_index", a2(py, m.kink_index, nk, NDOF)?)?;
    dict.set_item("kink_dz", a2(py, m.kink_dz, nk, NDOF)?)?;
    dict.set_item("kink_kappa", a2(py, m.kink_kappa, nk, nr)?)?;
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

