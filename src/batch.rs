//! The entry points the bindings call, in plain Rust: the batch fit of many tracks
//! in parallel, and the exports of one track or one vertex (their linearised
//! models for Millepede-II, their residual covariance). Each returns a plain
//! struct of flat arrays (row-major) with its state dimension `d`; the bindings
//! only convert them. `by_state_dim!` is the one place where the state dimension
//! (4 without a field, 5 with q/p) is chosen.

use crate::alignment::group::{choose_vertex, fit_and_cut, vertex_position, TrackInfo, TrackOutcome, VertexChoice, VertexInfo, VertexOutcome};
use crate::alignment::{AlignSpec, VertexOptions, NDOF};
use crate::fit::{fit_track, FitConfig, Status, Tracks, Workspace};
use crate::geometry::Detector;
use crate::vertex::{constrained, fit_group, linearised_model, mass_constraint, residual_derivs, track_reference_kinks, TrackRef, VertexConfig};
use rayon::prelude::*;

/// `f::<4>(args)` without a field, `f::<5>(args)` with one.
#[macro_export]
macro_rules! by_state_dim {
    ($det:expr, $f:ident ( $($a:expr),* $(,)? )) => {
        if $det.field.is_some() {
            $f::<5>($($a),*)
        } else {
            $f::<4>($($a),*)
        }
    };
}

/// The state dimension of tracks on `det`.
pub fn state_dim(det: &Detector) -> usize {
    if det.field.is_some() {
        5
    } else {
        4
    }
}

/// The results of `fit_all`: per track (nt), per hit (nh, two coordinates each).
#[derive(Clone, Debug, Default)]
pub struct FitOutput {
    pub d: usize,
    pub status: Vec<i32>,
    pub chi2: Vec<f64>,
    pub ndf: Vec<i32>,
    pub niter: Vec<i32>,
    /// z, state (d) and its covariance (d x d) at the first site; NaN for a failed track
    pub z: Vec<f64>,
    pub state: Vec<f64>,
    pub cov: Vec<f64>,
    /// trace of H C H^T (with `global`)
    pub hch_trace: Vec<f64>,
    /// per hit and coordinate: residual, pull, R_kk (NaN where not fitted)
    pub residual: Vec<f64>,
    pub pull: Vec<f64>,
    pub r_diag: Vec<f64>,
}

/// One track's share of `FitOutput`, written by the worker that fits it.
struct TrackSlot<'a> {
    state: &'a mut [f64],
    cov: &'a mut [f64],
    residual: &'a mut [f64],
    pull: &'a mut [f64],
    r_diag: &'a mut [f64],
}

/// Fit every track of the batch in parallel (rayon's current pool).
pub fn fit_all<const D: usize>(det: &Detector, tr: &Tracks, cfg: &FitConfig, global: bool) -> FitOutput {
    let (nt, nh) = (tr.len(), tr.hits.len());
    let nan = f64::NAN;
    let mut o = FitOutput {
        d: D,
        status: vec![0; nt],
        chi2: vec![0.0; nt],
        ndf: vec![0; nt],
        niter: vec![0; nt],
        z: vec![nan; nt],
        state: vec![nan; nt * D],
        cov: vec![nan; nt * D * D],
        hch_trace: vec![nan; if global { nt } else { 0 }],
        residual: vec![nan; 2 * nh],
        pull: vec![nan; 2 * nh],
        r_diag: vec![nan; 2 * nh],
    };
    // disjoint pieces per track, so that the workers write without sharing
    let lens: Vec<usize> = (0..nt).map(|t| 2 * (tr.off[t + 1] - tr.off[t])).collect();
    let res = split_lengths(&mut o.residual, lens.iter().copied());
    let pull = split_lengths(&mut o.pull, lens.iter().copied());
    let rd = split_lengths(&mut o.r_diag, lens.iter().copied());
    let slots: Vec<TrackSlot> = o.state.chunks_mut(D).zip(o.cov.chunks_mut(D * D)).zip(res).zip(pull).zip(rd).map(|((((state, cov), residual), pull), r_diag)| TrackSlot { state, cov, residual, pull, r_diag }).collect();
    let mut hch = vec![nan; nt];
    let per: Vec<_> = o.status.iter_mut().zip(o.chi2.iter_mut()).zip(o.ndf.iter_mut()).zip(o.niter.iter_mut()).zip(o.z.iter_mut()).zip(hch.iter_mut()).zip(slots).collect();
    per.into_par_iter().enumerate().with_min_len(64).for_each_init(Workspace::<D>::default, |ws, (t, ((((((status, chi2), ndf), niter), z), hk), slot))| {
        let r = fit_track::<D>(det, tr.hits_of(t), tr.p[t], tr.q[t], cfg, ws);
        (*status, *chi2, *ndf, *niter) = (r.status as i32, r.chi2, r.ndf, r.niter as i32);
        if matches!(r.status, Status::Ok | Status::NotConverged) {
            *z = ws.sites[0].z;
            write_track(ws, slot);
            if global {
                ws.compute_hch();
                let nr = ws.chain.rows.len();
                *hk = (0..nr).map(|k| ws.hch[k * nr + k]).sum();
            }
        }
    });
    if global {
        o.hch_trace = hch;
    }
    o
}

/// The first site's state and covariance, and every hit's residual, pull and R_kk.
fn write_track<const D: usize>(ws: &Workspace<D>, slot: TrackSlot) {
    let c0 = ws.state_covariance(0);
    for i in 0..D {
        slot.state[i] = ws.sm.x[0][i];
        for j in 0..D {
            slot.cov[i * D + j] = c0[(i, j)];
        }
    }
    for (s, site) in ws.sites.iter().enumerate() {
        if site.hit < 0 {
            continue;
        }
        let (a, b) = ws.chain.site_rows[s];
        for (c, row) in (a..b).enumerate() {
            let (r, rkk) = ws.residual(row as usize, s);
            let v = ws.chain.rows[row as usize].v;
            let k = site.hit as usize * 2 + c;
            slot.residual[k] = r;
            // a coordinate that the track alone determines has R_kk ~ 0 and no pull
            slot.pull[k] = if rkk > 1e-12 * v { r / rkk.sqrt() } else { 0.0 };
            slot.r_diag[k] = rkk.max(0.0);
        }
    }
}

/// `s` cut into consecutive pieces of the given lengths (summing to at most its length).
pub(crate) fn split_lengths<T>(mut s: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for n in lens {
        let (h, t) = std::mem::take(&mut s).split_at_mut(n);
        out.push(h);
        s = t;
    }
    out
}

/// The linearised model of one fitted track (`track_model`): n sites, nr rows.
#[derive(Clone, Debug, Default)]
pub struct TrackModel {
    pub d: usize,
    pub status: i32,
    pub chi2: f64,
    pub ndf: i32,
    /// per site: z, plane, smoothed state (d)
    pub site_z: Vec<f64>,
    pub site_plane: Vec<i64>,
    pub states: Vec<f64>,
    /// per transport (n - 1): F (d x d), Q (d x d), b (d): x_{s+1} = F x_s + b + w
    pub f: Vec<f64>,
    pub q: Vec<f64>,
    pub b: Vec<f64>,
    /// per row: site, h (d), variance, linearised measurement, residual at the fitted
    /// states, hit, coordinate, the alignment derivatives (NDOF) and their parameter
    /// indices (-1: not free)
    pub row_site: Vec<i64>,
    pub h: Vec<f64>,
    pub var: Vec<f64>,
    pub m_lin: Vec<f64>,
    pub residual: Vec<f64>,
    pub row_hit: Vec<i64>,
    pub row_coord: Vec<i64>,
    pub dalpha: Vec<f64>,
    pub dalpha_index: Vec<i64>,
    /// with the kinks moving with their sensors (gradient profile or marginal), per
    /// moving kink (`scatterers::moving_kink_rows`): its site, the parameter indices that
    /// move it and their dz/dalpha (NDOF each, -1 / 0 padded) and per row its kappa
    pub kink_site: Vec<i64>,
    pub kink_index: Vec<i64>,
    pub kink_dz: Vec<f64>,
    pub kink_kappa: Vec<f64>,
}

/// Fit one track and export its model; Err if an alignment derivative cannot be
/// formed. A failed fit gives the status alone (empty arrays).
pub fn track_model<const D: usize>(det: &Detector, tr: &Tracks, t: usize, cfg: &FitConfig, spec: &AlignSpec) -> Result<TrackModel, String> {
    let mut ws = Workspace::<D>::default();
    let r = fit_track::<D>(det, tr.hits_of(t), tr.p[t], tr.q[t], cfg, &mut ws);
    let mut m = TrackModel { d: D, status: r.status as i32, chi2: r.chi2, ndf: r.ndf, ..Default::default() };
    if r.status == Status::Ok && !export_fitted(det, &ws, spec, true, &mut m) {
        return Err("track parallel to a plane".into());
    }
    Ok(m)
}

/// The model of the fitted track in `ws` into `m`; false (m partly filled) when an
/// alignment derivative cannot be formed. `kinks`: with the moving kinks' rows (a track
/// record's; a vertex record carries the measurement derivatives only).
fn export_fitted<const D: usize>(det: &Detector, ws: &Workspace<D>, spec: &AlignSpec, kinks: bool, m: &mut TrackModel) -> bool {
    let n = ws.sites.len();
    m.site_z = ws.sites.iter().map(|s| s.z).collect();
    m.site_plane = ws.sites.iter().map(|s| s.plane as i64).collect();
    m.states = ws.sm.x.iter().flat_map(|x| x.iter().copied()).collect();
    for s in 0..n.saturating_sub(1) {
        let (f, q) = ws.chain.transport(s);
        // row-major: nalgebra stores by column
        m.f.extend((0..D * D).map(|k| f[(k / D, k % D)]));
        m.q.extend((0..D * D).map(|k| q[(k / D, k % D)]));
        m.b.extend(ws.chain.b[s].iter().copied());
    }
    for (s, site) in ws.sites.iter().enumerate() {
        let (a, b) = ws.chain.site_rows[s];
        let mut dd = [[0.0; NDOF]; 2];
        let al = spec.plane_alignable[site.plane];
        if a < b {
            match spec.site_derivative(det, site.plane, site.z, &ws.sm.x[s]) {
                None => return false,
                Some(d) => dd = d.map_or(dd, |d| d.1),
            }
        }
        for (c, row) in (a..b).enumerate() {
            let r = &ws.chain.rows[row as usize];
            m.row_site.push(s as i64);
            m.h.extend(r.h.iter().copied());
            m.var.push(r.v);
            m.m_lin.push(r.m);
            m.residual.push(ws.residual(row as usize, s).0);
            m.row_hit.push(site.hit as i64);
            m.row_coord.push(c as i64);
            for k in 0..NDOF {
                m.dalpha.push(if al >= 0 { dd[c][k] } else { 0.0 });
                m.dalpha_index.push(if al >= 0 { spec.par_index[al as usize][k] as i64 } else { -1 });
            }
        }
    }
    if kinks && spec.gradient != crate::scatterers::Gradient::Fixed {
        let Some(kinks) = crate::scatterers::moving_kink_rows(&det.planes, det.field.as_ref(), spec, ws) else {
            return false;
        };
        for k in kinks {
            m.kink_site.push(k.site as i64);
            m.kink_index.extend((0..NDOF).map(|i| if i < k.l { k.par[i] as i64 } else { -1 }));
            m.kink_dz.extend((0..NDOF).map(|i| if i < k.l { k.dz[i] } else { 0.0 }));
            m.kink_kappa.extend(k.kappa);
        }
    }
    true
}

/// The model's alignment derivatives again, at the states `xs` (a vertex track's, after
/// the vertex update: where the vertex-constrained chi2's gradient is taken). False if
/// one cannot be formed.
fn derivatives_at<const D: usize>(det: &Detector, ws: &Workspace<D>, spec: &AlignSpec, xs: &[crate::kalman::Vecd<D>], m: &mut TrackModel) -> bool {
    let mut row = 0;
    for (s, site) in ws.sites.iter().enumerate() {
        let (a, b) = ws.chain.site_rows[s];
        if a < b {
            match spec.site_derivative(det, site.plane, site.z, &xs[s]) {
                None => return false,
                Some(Some((_, dd))) => {
                    for (c, d) in dd.iter().enumerate().take((b - a) as usize) {
                        m.dalpha[(row + c) * NDOF..(row + c + 1) * NDOF].copy_from_slice(d);
                    }
                }
                Some(None) => {}
            }
        }
        row += (b - a) as usize;
    }
    true
}

/// The linear model of one vertex (`vertex_model`): nv tracks in the vertex, nk
/// material kinks between their reference sites and z0, m vertex parameters.
#[derive(Clone, Debug, Default)]
pub struct VertexModel {
    pub d: usize,
    /// every track of the group: its outcome and, when good, its model
    pub tracks: Vec<(TrackInfo, Option<TrackModel>)>,
    /// the good tracks' positions in the group
    pub vertex_tracks: Vec<i64>,
    pub outcome: VertexInfo,
    /// with an accepted vertex:
    pub z0: f64,
    pub theta: Vec<f64>,
    pub theta_cov: Vec<f64>,
    pub ref_site: Vec<i64>,
    pub ref_p: Vec<f64>,
    pub ref_cov: Vec<f64>,
    pub f_tot: Vec<f64>,
    pub p_new: Vec<f64>,
    /// dp/dv (nv x d x 3), dp/dq (nv x d x (d - 2))
    pub dp_dv: Vec<f64>,
    pub dp_dq: Vec<f64>,
    pub kink_track: Vec<i64>,
    pub kink_g: Vec<f64>,
    pub kink_q: Vec<f64>,
    /// with a mass constraint: m^2 and its gradient over theta
    pub mass: Option<(f64, Vec<f64>)>,
}

fn flat<const R: usize, const C: usize>(m: &nalgebra::SMatrix<f64, R, C>) -> impl Iterator<Item = f64> + '_ {
    (0..R * C).map(move |k| m[(k / C, k % C)])
}

/// Fit the tracks t0..t1 as one vertex, with the track and vertex selection of the
/// accumulation (`alignment::group`), and export the vertex's linear model.
#[allow(clippy::too_many_arguments)]
pub fn vertex_model<const D: usize>(det: &Detector, tr: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, max_chi2_ndf: f64) -> Result<VertexModel, String> {
    let mut wss: Vec<Workspace<D>> = Vec::new();
    let mut info = Vec::new();
    let good = fit_and_cut(det, tr, t0, t1, cfg, max_chi2_ndf, &mut wss, &mut info);
    let mut out = VertexModel { d: D, ..Default::default() };
    for (j, inf) in info.into_iter().enumerate() {
        let mut tm = None;
        let mut inf = inf;
        if good.contains(&j) {
            let mut m = TrackModel { d: D, status: 0, chi2: inf.1, ndf: inf.2, ..Default::default() };
            if !export_fitted(det, &wss[j], spec, false, &mut m) {
                inf.0 = TrackOutcome::NoDerivative; // still in the vertex fit, as in the accumulation
            }
            tm = Some(m);
        }
        out.tracks.push((inf, tm));
    }
    out.vertex_tracks = good.iter().map(|&j| j as i64).collect();
    let (vf, refs) = match choose_vertex(det, &mut wss, &good, &tr.p[t0..t1], cfg, vo) {
        VertexChoice::Accepted(vf, refs) => (vf, refs),
        VertexChoice::Rejected(v) => {
            out.outcome = v;
            return Ok(out);
        }
    };
    let nv = good.len();
    out.outcome = (VertexOutcome::Used, vf.chi2, vf.ndf, nv as i32, vertex_position(&vf));
    if refs.iter().any(|r| residual_derivs(r).is_none()) {
        out.outcome.0 = VertexOutcome::FitFailed;
        return Ok(out);
    }
    // the references again at the final z0 (the same extrapolation), with their kinks
    let pg: Vec<f64> = good.iter().map(|&j| tr.p[t0 + j]).collect();
    let krefs: Vec<TrackRef<D>> = wss[..nv].iter().zip(&pg).map(|(ws, &pt)| track_reference_kinks(det, ws, vf.z0, pt, cfg)).collect::<Option<_>>().ok_or("vertex reference extrapolation failed")?;
    // the vertex tracks' derivatives at their vertex-updated states (`wss[k]` is track good[k])
    for (k, &j) in good.iter().enumerate() {
        let (info, model) = &mut out.tracks[j];
        if let (TrackOutcome::Ok, Some(m)) = (info.0, model.as_mut()) {
            let dp = vf.p_new[k] - refs[k].p;
            let ok = match crate::vertex::updated_states(&wss[k], &refs[k], &dp) {
                Some((xs, _)) => derivatives_at(det, &wss[k], spec, &xs, m),
                None => false,
            };
            if !ok {
                info.0 = TrackOutcome::NoDerivative;
            }
        }
    }
    export_vertex_fit(&vf, &krefs, &vo.fit, &mut out);
    Ok(out)
}

/// One vertex candidate's Millepede record (`vertex_record`): per track of the group its
/// outcome and, for the good ones, the planes of its measured sites; the vertex's
/// outcome; the record of an accepted vertex, or why it has none.
#[derive(Clone, Debug)]
pub struct VertexRecordOut {
    pub tracks: Vec<TrackInfo>,
    pub planes: Vec<Vec<i64>>,
    pub vertex_tracks: Vec<i64>,
    pub outcome: VertexInfo,
    pub has_derivatives: bool,
    pub record: Result<crate::mille::VertexRecord, crate::mille::NoRecord>,
}

/// Fit tracks t0..t1, cut them and their vertex as the accumulation does
/// (`fit_and_cut`, `choose_vertex`), and build the accepted vertex's record from the
/// fits directly (`mille::vertex_record`; `vertex_model` is the same model exported).
#[allow(clippy::too_many_arguments)]
pub fn vertex_record<const D: usize>(det: &Detector, tr: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, max_chi2_ndf: f64, bs: Option<crate::mille::BeamSpotW>) -> VertexRecordOut {
    vertex_record_in::<D>(det, tr, t0, t1, cfg, vo, spec, max_chi2_ndf, bs, &mut Vec::new())
}

/// `vertex_record` in the workspaces `wss` (reused between groups).
#[allow(clippy::too_many_arguments)]
fn vertex_record_in<const D: usize>(det: &Detector, tr: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, max_chi2_ndf: f64, bs: Option<crate::mille::BeamSpotW>, wss: &mut Vec<Workspace<D>>) -> VertexRecordOut {
    let mut info = Vec::new();
    let good = fit_and_cut(det, tr, t0, t1, cfg, max_chi2_ndf, wss, &mut info);
    let mut planes = vec![Vec::new(); t1 - t0];
    for &j in &good {
        let ws = &wss[j];
        planes[j] = ws.sites.iter().zip(&ws.chain.site_rows).filter(|(_, r)| r.0 < r.1).map(|(s, _)| s.plane as i64).collect();
    }
    let has_derivatives = good.iter().any(|&j| planes[j].iter().any(|&p| spec.plane_alignable[p as usize] >= 0 && spec.par_index[spec.plane_alignable[p as usize] as usize].iter().any(|&x| x >= 0)));
    let mut out = VertexRecordOut {
        tracks: info,
        planes,
        vertex_tracks: good.iter().map(|&j| j as i64).collect(),
        outcome: (VertexOutcome::TooFewTracks, f64::NAN, 0, 0, [f64::NAN; 3]),
        has_derivatives,
        record: Err(crate::mille::NoRecord::Numerical),
    };
    let (vf, refs) = match choose_vertex(det, wss, &good, &tr.p[t0..t1], cfg, vo) {
        VertexChoice::Accepted(vf, refs) => (vf, refs),
        VertexChoice::Rejected(v) => {
            out.outcome = v;
            return out;
        }
    };
    let nv = good.len();
    out.outcome = (VertexOutcome::Used, vf.chi2, vf.ndf, nv as i32, vertex_position(&vf));
    if refs.iter().any(|r| residual_derivs(r).is_none()) {
        out.outcome.0 = VertexOutcome::FitFailed;
        return out;
    }
    let mass = vo.fit.mass.as_ref().map(|m| &m.daughters[..]);
    out.record = crate::mille::vertex_record(det, &wss[..nv], &refs, &vf, mass, spec, bs);
    if let Err(crate::mille::NoRecord::Derivative(i)) = out.record {
        out.tracks[good[i]].0 = TrackOutcome::NoDerivative;
    }
    out
}

/// The Millepede records of every vertex candidate (`groups`: track offsets; a group of
/// two or more tracks), in parallel, each as `vertex_record` builds it: per group its
/// vertex outcome and, when it has a record, the record's bytes as pede reads them
/// (`Rows::record_bytes`); per track its outcome and measured planes.
#[derive(Clone, Debug, Default)]
pub struct VertexRecords {
    pub vertex: Vec<VertexInfo>,
    /// per group: 1 a record (its bytes), 0 none (a rejected vertex, a track without
    /// derivatives, a numerical failure, a group of one track)
    pub has_record: Vec<bool>,
    /// per group: a record holding non-finite numbers (not written)
    pub not_finite: Vec<bool>,
    pub has_derivatives: Vec<bool>,
    pub measurements: Vec<i64>,
    pub bytes: Vec<u8>,
    pub byte_offsets: Vec<i64>,
    pub tracks: Vec<TrackInfo>,
    pub in_vertex: Vec<bool>,
    pub planes: Vec<i64>,
    pub plane_offsets: Vec<i64>,
}

#[allow(clippy::too_many_arguments)]
pub fn vertex_records<const D: usize>(det: &Detector, tr: &Tracks, groups: &[usize], cfg: &FitConfig, vo: &VertexOptions, spec: &AlignSpec, max_chi2_ndf: f64, bs: Option<crate::mille::BeamSpotW>, double: bool, threads: usize) -> VertexRecords {
    let ng = groups.len().saturating_sub(1);
    let chunk = ng.div_ceil(8 * threads.max(1)).max(1);
    let parts: Vec<VertexRecords> = (0..ng.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let mut out = VertexRecords::default();
            let mut wss: Vec<Workspace<D>> = Vec::new();
            for g in c * chunk..((c + 1) * chunk).min(ng) {
                let (t0, t1) = (groups[g], groups[g + 1]);
                let nb = out.bytes.len();
                let (mut rec, mut fin, mut der, mut nm) = (false, false, false, 0);
                if t1 - t0 >= 2 {
                    let vr = vertex_record_in(det, tr, t0, t1, cfg, vo, spec, max_chi2_ndf, bs, &mut wss);
                    if let Ok(r) = &vr.record {
                        rec = true;
                        der = vr.has_derivatives;
                        if der {
                            match r.rows.record_bytes(double, &r.label, &mut out.bytes) {
                                Some(n) => nm = n as i64,
                                None => {
                                    out.bytes.truncate(nb);
                                    fin = true;
                                }
                            }
                        }
                    }
                    let mut inv = vec![false; t1 - t0];
                    for &j in &vr.vertex_tracks {
                        inv[j as usize] = true;
                    }
                    out.in_vertex.extend(inv);
                    out.vertex.push(vr.outcome);
                    out.tracks.extend(vr.tracks);
                    for pl in vr.planes {
                        out.planes.extend(pl);
                        out.plane_offsets.push(out.planes.len() as i64);
                    }
                } else {
                    out.vertex.push((VertexOutcome::TooFewTracks, f64::NAN, 0, 0, [f64::NAN; 3]));
                    for _ in t0..t1 {
                        out.tracks.push((TrackOutcome::Ok, f64::NAN, 0));
                        out.in_vertex.push(false);
                        out.plane_offsets.push(out.planes.len() as i64);
                    }
                }
                out.has_record.push(rec);
                out.not_finite.push(fin);
                out.has_derivatives.push(der);
                out.measurements.push(nm);
                out.byte_offsets.push(out.bytes.len() as i64);
            }
            out
        })
        .collect();
    let mut all = VertexRecords { byte_offsets: vec![0], plane_offsets: vec![0], ..Default::default() };
    all.bytes.reserve(parts.iter().map(|p| p.bytes.len()).sum());
    for p in parts {
        let (b0, p0) = (all.bytes.len() as i64, all.planes.len() as i64);
        all.vertex.extend(p.vertex);
        all.has_record.extend(p.has_record);
        all.not_finite.extend(p.not_finite);
        all.has_derivatives.extend(p.has_derivatives);
        all.measurements.extend(p.measurements);
        all.bytes.extend(p.bytes);
        all.byte_offsets.extend(p.byte_offsets.iter().map(|o| o + b0));
        all.tracks.extend(p.tracks);
        all.in_vertex.extend(p.in_vertex);
        all.planes.extend(p.planes);
        all.plane_offsets.extend(p.plane_offsets.iter().map(|o| o + p0));
    }
    all
}

fn export_vertex_fit<const D: usize>(vf: &crate::vertex::VertexFit<D>, krefs: &[TrackRef<D>], vcfg: &VertexConfig, out: &mut VertexModel) {
    let m = vf.theta.len();
    out.z0 = vf.z0;
    out.theta = vf.theta.iter().copied().collect();
    out.theta_cov = (0..m * m).map(|k| vf.cov[(k / m, k % m)]).collect();
    for (i, r) in krefs.iter().enumerate() {
        let (pi, a, b) = linearised_model::<D>(&vf.theta, i, vf.z0);
        out.ref_site.push(r.site as i64);
        out.ref_p.extend(r.p.iter().copied());
        out.ref_cov.extend(flat(&r.cin));
        out.f_tot.extend(flat(&r.f_tot));
        out.p_new.extend(pi.iter().copied());
        out.dp_dv.extend((0..D * 3).map(|k| a[(k / 3, k % 3)]));
        out.dp_dq.extend((0..D * (D - 2)).map(|k| b[(k / (D - 2), k % (D - 2))]));
        for (g, q) in &r.kinks {
            out.kink_track.push(i as i64);
            out.kink_g.extend(flat(g));
            out.kink_q.extend(flat(q));
        }
    }
    if let Some(mh) = &vcfg.mass {
        let (m2, g) = mass_constraint(&vf.theta, &mh.daughters);
        out.mass = Some((m2, g.iter().copied().collect()));
    }
}

/// A vertex fitted to a batch of tracks and the constrained residuals (`vertex_fit`):
/// nr rows over all tracks, m vertex parameters.
#[derive(Clone, Debug, Default)]
pub struct VertexSolution {
    pub d: usize,
    pub residual: Vec<f64>,
    /// H C H^T (nr x nr) with the vertex constraint
    pub hch: Vec<f64>,
    pub var: Vec<f64>,
    pub row_track: Vec<i64>,
    pub row_hit: Vec<i64>,
    pub row_coord: Vec<i64>,
    pub chi2_tracks: Vec<f64>,
    pub chi2_vertex: f64,
    pub ndf_vertex: i32,
    pub theta: Vec<f64>,
    pub theta_cov: Vec<f64>,
    pub z0: f64,
    pub outer_iterations: usize,
    pub ref_p: Vec<f64>,
    pub ref_cov: Vec<f64>,
    pub p_new: Vec<f64>,
}

/// Fit every track of the batch, their common vertex, and the constrained residuals
/// and H C H^T over all their rows (tracks in order, rows in site order) without
/// refitting the tracks.
pub fn vertex_solution<const D: usize>(det: &Detector, tr: &Tracks, cfg: &FitConfig, vcfg: &VertexConfig) -> Result<VertexSolution, String> {
    let mut wss: Vec<Workspace<D>> = Vec::with_capacity(tr.len());
    let mut out = VertexSolution { d: D, ..Default::default() };
    for t in 0..tr.len() {
        let mut ws = Workspace::<D>::default();
        let r = fit_track::<D>(det, tr.hits_of(t), tr.p[t], tr.q[t], cfg, &mut ws);
        if r.status != Status::Ok {
            return Err(format!("track {t} failed: {}", TrackOutcome::NAMES[r.status as usize]));
        }
        out.chi2_tracks.push(r.chi2);
        wss.push(ws);
    }
    let (vf, refs) = fit_group(det, &wss, &tr.p, cfg, vcfg).ok_or("vertex fit failed")?;
    let (r, h, _offs) = constrained(&mut wss, &refs, &vf).ok_or("vertex update failed")?;
    let nr = r.len();
    for (t, ws) in wss.iter().enumerate() {
        for (s, site) in ws.sites.iter().enumerate() {
            let (a, b) = ws.chain.site_rows[s];
            for (c, row) in (a..b).enumerate() {
                out.row_track.push(t as i64);
                out.row_hit.push((tr.off[t] + site.hit as usize) as i64);
                out.row_coord.push(c as i64);
                out.var.push(ws.chain.rows[row as usize].v);
            }
        }
    }
    let m = vf.theta.len();
    out.residual = r;
    out.hch = (0..nr * nr).map(|k| h[(k / nr, k % nr)]).collect();
    (out.chi2_vertex, out.ndf_vertex, out.z0, out.outer_iterations) = (vf.chi2, vf.ndf, vf.z0, vf.outer_iterations);
    out.theta = vf.theta.iter().copied().collect();
    out.theta_cov = (0..m * m).map(|k| vf.cov[(k / m, k % m)]).collect();
    for (i, r) in refs.iter().enumerate() {
        out.ref_p.extend(r.p.iter().copied());
        out.ref_cov.extend(flat(&r.cin));
        out.p_new.extend(vf.p_new[i].iter().copied());
    }
    Ok(out)
}

/// One track's full residual covariance (`track_covariance`): nr rows, n sites.
#[derive(Clone, Debug, Default)]
pub struct TrackCovariance {
    pub d: usize,
    pub status: i32,
    pub chi2: f64,
    pub ndf: i32,
    /// R = V - H C H^T (nr x nr), empty for a failed fit
    pub r: Vec<f64>,
    pub row_hit: Vec<i64>,
    pub row_coord: Vec<i64>,
    pub residual: Vec<f64>,
    pub site_states: Vec<f64>,
    pub site_z: Vec<f64>,
    pub site_plane: Vec<i64>,
}

/// Fit track t and form R = V - H C H^T over all its rows.
pub fn track_covariance<const D: usize>(det: &Detector, tr: &Tracks, t: usize, cfg: &FitConfig) -> TrackCovariance {
    let mut ws = Workspace::<D>::default();
    let res = fit_track::<D>(det, tr.hits_of(t), tr.p[t], tr.q[t], cfg, &mut ws);
    let mut out = TrackCovariance { d: D, status: res.status as i32, chi2: res.chi2, ndf: res.ndf, ..Default::default() };
    if !matches!(res.status, Status::Ok | Status::NotConverged) {
        return out;
    }
    ws.compute_hch();
    let nr = ws.chain.rows.len();
    for (s, site) in ws.sites.iter().enumerate() {
        let (a, b) = ws.chain.site_rows[s];
        for (c, row) in (a..b).enumerate() {
            out.row_hit.push(site.hit as i64);
            out.row_coord.push(c as i64);
            out.residual.push(ws.residual(row as usize, s).0);
        }
    }
    out.r = (0..nr * nr).map(|k| if k / nr == k % nr { ws.chain.rows[k / nr].v } else { 0.0 } - ws.hch[k]).collect();
    out.site_states = ws.sm.x.iter().flat_map(|x| x.iter().copied()).collect();
    out.site_z = ws.sites.iter().map(|s| s.z).collect();
    out.site_plane = ws.sites.iter().map(|s| s.plane as i64).collect();
    out
}
