//! Closed-form alignment: derivatives of the residuals with respect to the
//! alignment parameters and their accumulation over tracks into the normal
//! equations (theory.md section 4):
//!
//!   b = sum D^T V^-1 r,   M = sum D^T V^-1 R V^-1 D,   R = V - H C H^T,
//!
//! where C is the global covariance of the track (so M contains the cross
//! terms between the planes of a track). The Newton step is M delta = -b.

use nalgebra::{Matrix3, Vector3};

use crate::fit::Workspace;
use crate::kalman::Vecd;
use crate::geometry::{MeasKind, Plane};

pub const NDOF: usize = 6;

/// What may move: per plane its alignable, per alignable its frame and the
/// index of each of its six dofs among the free parameters (-1: not free).
#[derive(Clone, Debug)]
pub struct AlignSpec {
    pub plane_alignable: Vec<i32>,
    pub frame_origin: Vec<Vector3<f64>>,
    pub frame_axes: Vec<Matrix3<f64>>,
    pub par_index: Vec<[i32; NDOF]>,
    pub n_par: usize,
}

/// d r / d(Tx, Ty, Tz, Rx, Ry, Rz) of the measured coordinate(s) of a plane
/// crossed by the (fixed) track state (x, y, tx, ty) at z, for a small rigid
/// move of the plane in the alignable frame (o, Q) per the contract:
/// p' = o + Q (dR (Q^T (p - o)) + t). The crossing point q moves in the plane's
/// local frame by -R^T P Delta, with Delta = Q (t + w x Q^T (q - o)) the
/// displacement of the plane at q and P = I - d n^T / (n.d) the projection
/// along the track onto the plane; r = m - h, so D = dh/d(u,v) R^T P Delta'.
pub fn derivative(plane: &Plane, kind: MeasKind, s: [f64; 4], z: f64, o: &Vector3<f64>, q_axes: &Matrix3<f64>, out: &mut [[f64; NDOF]; 2]) -> Option<usize> {
    let c = crate::geometry::cross(plane, s[0], s[1], z, s[2], s[3])?;
    let n = plane.normal();
    let d = Vector3::new(s[2], s[3], 1.0);
    let nd = n.dot(&d);
    // rows u, v of R^T P (2 x 3)
    let rt = plane.rot.transpose();
    let mut jp = [[0.0; 3]; 2];
    for r in 0..2 {
        let rr = rt.row(r);
        let rd = rr.dot(&d.transpose());
        for k in 0..3 {
            jp[r][k] = rr[k] - rd * n[k] / nd;
        }
    }
    // dDelta/d(t, w) = Q [I | -[l]x], l = Q^T (q - o)
    let l = q_axes.transpose() * (c.point - o);
    let mut ddelta = [[0.0; NDOF]; 3];
    for i in 0..3 {
        for k in 0..3 {
            ddelta[i][k] = q_axes[(i, k)];
        }
        // Q (w x l) = Q [-l]x w ; [-l]x = [[0, l2, -l1], [-l2, 0, l0], [l1, -l0, 0]]
        let m = [[0.0, l[2], -l[1]], [-l[2], 0.0, l[0]], [l[1], -l[0], 0.0]];
        for k in 0..3 {
            let mut acc = 0.0;
            for j in 0..3 {
                acc += q_axes[(i, j)] * m[j][k];
            }
            ddelta[i][3 + k] = acc;
        }
    }
    // d(u,v)/dalpha = +(R^T P) dDelta/dalpha  (r = m - h and h moves by -R^T P Delta)
    let mut duv = [[0.0; NDOF]; 2];
    for r in 0..2 {
        for k in 0..NDOF {
            duv[r][k] = (0..3).map(|i| jp[r][i] * ddelta[i][k]).sum();
        }
    }
    let (u, v) = (c.uv[0], c.uv[1]);
    let nrow = match kind {
        MeasKind::Pixel => {
            *out = duv;
            2
        }
        MeasKind::Strip => {
            out[0] = duv[0];
            1
        }
        MeasKind::Radial => {
            let rr = (u * u + v * v).sqrt().max(1e-12);
            for k in 0..NDOF {
                out[0][k] = (u * duv[0][k] + v * duv[1][k]) / rr;
            }
            1
        }
        MeasKind::Azimuthal => {
            let r2 = (u * u + v * v).max(1e-24);
            for k in 0..NDOF {
                out[0][k] = (u * duv[1][k] - v * duv[0][k]) / r2;
            }
            1
        }
    };
    Some(nrow)
}

/// Normal equations and bookkeeping summed over tracks.
#[derive(Clone, Debug)]
pub struct Accum {
    pub n: usize,
    pub b: Vec<f64>,
    /// full symmetric n x n, row-major (empty when sparse)
    pub m: Vec<f64>,
    /// sparse M for large systems: key p * n + q -> value
    pub sparse: Option<std::collections::HashMap<u64, f64, FastHash>>,
    pub chi2: f64,
    pub ndf: i64,
    pub tracks: u64,
    pub hits: Vec<u64>,
}

/// A multiplicative hasher for the sparse M's integer keys (the default SipHash is
/// several times slower here, and the keys are not adversarial).
#[derive(Clone, Copy, Default, Debug)]
pub struct FastHasher(u64);

impl std::hash::Hasher for FastHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(5) ^ b as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ (k >> 32);
    }
}

pub type FastHash = std::hash::BuildHasherDefault<FastHasher>;

impl Accum {
    pub fn new(n: usize, n_alignables: usize) -> Accum {
        Accum { n, b: vec![0.0; n], m: vec![0.0; n * n], sparse: None, chi2: 0.0, ndf: 0, tracks: 0, hits: vec![0; n_alignables] }
    }
    /// A sparse accumulator: M as a map (memory ~ non-zeros, for 10^4-10^5 parameters).
    pub fn new_sparse(n: usize, n_alignables: usize) -> Accum {
        Accum { n, b: vec![0.0; n], m: Vec::new(), sparse: Some(Default::default()), chi2: 0.0, ndf: 0, tracks: 0, hits: vec![0; n_alignables] }
    }
    #[inline]
    pub fn add_m(&mut self, p: usize, q: usize, v: f64) {
        match &mut self.sparse {
            None => self.m[p * self.n + q] += v,
            Some(map) => *map.entry((p * self.n + q) as u64).or_insert(0.0) += v,
        }
    }
    pub fn add(&mut self, o: &Accum) {
        for (a, b) in self.b.iter_mut().zip(&o.b) {
            *a += b;
        }
        for (a, b) in self.m.iter_mut().zip(&o.m) {
            *a += b;
        }
        // each key gets one addend per part, in the order of the parts: deterministic
        if let (Some(map), Some(om)) = (&mut self.sparse, &o.sparse) {
            for (k, v) in om {
                *map.entry(*k).or_insert(0.0) += v;
            }
        }
        self.chi2 += o.chi2;
        self.ndf += o.ndf;
        self.tracks += o.tracks;
        for (a, b) in self.hits.iter_mut().zip(&o.hits) {
            *a += b;
        }
    }
}

/// Per-vertex outcome: status (0 used, 1 vertex fit failed, 2 above the vertex chi2/ndf
/// cut, 3 fewer than two good tracks), chi2, ndf, tracks in the fit, position.
pub type VertexInfo = (i32, f64, i32, i32, [f64; 3]);

/// Vertex options of the accumulation.
#[derive(Clone, Debug)]
pub struct VertexOptions {
    pub fit: crate::vertex::VertexConfig,
    pub max_chi2_ndf: f64,
}

/// Fit and accumulate many tracks, grouped: group g is tracks groups[g]..groups[g+1];
/// a group of one is a single track, a larger one a vertex (with `vtx`) whose tracks
/// are accumulated together with the vertex constraint; tracks of a rejected vertex
/// are accumulated alone. Deterministic for any number of threads: groups are summed
/// in fixed chunks (in order) and the chunks are added in order.
/// Per track: (status, chi2, ndf): status = the fit status, or 6 = outlier
/// (chi2/ndf above the cut), 7 = no derivative (track parallel to a plane).
#[allow(clippy::too_many_arguments)]
pub fn accumulate_many<const D: usize>(
    det: &crate::geometry::Detector,
    hits: &[crate::fit::Hit],
    off: &[usize],
    p: &[f64],
    q: &[f64],
    groups: &[usize],
    cfg: &crate::fit::FitConfig,
    spec: &AlignSpec,
    max_chi2_ndf: f64,
    local: bool,
    vtx: Option<&VertexOptions>,
    sparse: bool,
) -> (Accum, Vec<(i32, f64, i32)>, Vec<VertexInfo>) {
    use crate::fit::{fit_track, Status};
    use rayon::prelude::*;
    let nt = off.len().saturating_sub(1);
    let ng = groups.len().saturating_sub(1);
    let n = spec.n_par;
    let nal = spec.frame_origin.len();
    let new_acc = || if sparse { Accum::new_sparse(n, nal) } else { Accum::new(n, nal) };
    // groups per chunk: about 1024 tracks' worth, more for large dense systems (zeroing M)
    let per = if sparse { 8192 } else { (n * n / 256).max(1024) };
    let chunk = (per * ng / nt.max(1)).max(1);
    let nchunks = ng.div_ceil(chunk);
    // partial sums alive at once: bounded memory (~1 GB), independent of the thread count
    let wave = if sparse { 8 } else { ((1usize << 30) / (8 * n * n).max(1)).clamp(1, 16) };
    let mut total = new_acc();
    let mut info = Vec::with_capacity(nt);
    let mut vinfo = Vec::new();
    let mut c0 = 0;
    while c0 < nchunks {
        let c1 = (c0 + wave).min(nchunks);
        let parts: Vec<(Accum, Vec<(i32, f64, i32)>, Vec<VertexInfo>)> = (c0..c1)
            .into_par_iter()
            .map(|c| {
                let mut acc = new_acc();
                let mut wss: Vec<Workspace<D>> = vec![Workspace::<D>::default()];
                let mut scratch = RowDerivs::default();
                let mut slot = vec![-1i32; n];
                let (g0, g1) = (c * chunk, ((c + 1) * chunk).min(ng));
                let mut inf = Vec::with_capacity(groups[g1] - groups[g0]);
                let mut vin = Vec::new();
                for g in g0..g1 {
                    let (t0, t1) = (groups[g], groups[g + 1]);
                    let size = t1 - t0;
                    while wss.len() < size {
                        wss.push(Workspace::<D>::default());
                    }
                    // fit every track of the group; keep the good ones at the front
                    let mut good: Vec<usize> = Vec::with_capacity(size);
                    let first = inf.len();
                    for (j, t) in (t0..t1).enumerate() {
                        let r = fit_track::<D>(det, &hits[off[t]..off[t + 1]], p[t], q[t], cfg, &mut wss[j]);
                        let mut status = r.status as i32;
                        if r.status == Status::Ok {
                            if r.ndf > 0 && r.chi2 / r.ndf as f64 > max_chi2_ndf {
                                status = 6;
                            } else {
                                good.push(j);
                            }
                        }
                        inf.push((status, r.chi2, r.ndf));
                    }
                    let mut as_vertex = false;
                    // wss position -> track index within the group
                    let mut pos_track: Vec<usize> = (0..size).collect();
                    if let (Some(vo), true) = (vtx, size >= 2) {
                        if good.len() >= 2 {
                            for (k, &j) in good.iter().enumerate() {
                                wss.swap(k, j);
                            }
                            let ng_ = good.len();
                            let pg: Vec<f64> = good.iter().map(|&j| p[t0 + j]).collect();
                            match crate::vertex::fit_group(det, &wss[..ng_], &pg, cfg, &vo.fit) {
                                Some((vf, refs)) => {
                                    let v = [vf.theta[0], vf.theta[1], vf.theta[2]];
                                    if vf.ndf > 0 && vf.chi2 / vf.ndf as f64 > vo.max_chi2_ndf {
                                        vin.push((2, vf.chi2, vf.ndf, ng_ as i32, v));
                                    } else {
                                        let ok = accumulate_vertex(&det.planes, spec, &mut wss[..ng_], &refs, &vf, local, &mut scratch, &mut slot, &mut acc);
                                        if ok {
                                            vin.push((0, vf.chi2, vf.ndf, ng_ as i32, v));
                                            as_vertex = true;
                                        } else {
                                            vin.push((1, vf.chi2, vf.ndf, ng_ as i32, v));
                                        }
                                    }
                                }
                                None => vin.push((1, f64::NAN, 0, ng_ as i32, [f64::NAN; 3])),
                            }
                            // the good tracks now sit at the front of wss, in `good` order
                            pos_track = good.clone();
                            good = (0..ng_).collect();
                        } else {
                            vin.push((3, f64::NAN, 0, good.len() as i32, [f64::NAN; 3]));
                        }
                    }
                    if !as_vertex {
                        // single tracks (or the tracks of a rejected vertex)
                        for &j in &good {
                            if !accumulate_track(&det.planes, spec, &mut wss[j], local, &mut scratch, &mut acc) {
                                inf[first + pos_track[j]].0 = 7;
                            }
                        }
                    }
                }
                (acc, inf, vin)
            })
            .collect();
        for (acc, inf, vin) in parts {
            total.add(&acc);
            info.extend(inf);
            vinfo.extend(vin);
        }
        c0 = c1;
    }
    (total, info, vinfo)
}

/// Accumulate the tracks of an accepted vertex as one object: per track its own
/// contribution, plus the vertex's (theory section 6): with E = D_alpha^T V^-1 D_p
/// (alignment parameters x the tracks' reference states),
///   b += E (p' - p),   M -= E (C' - blockdiag C_in) E^T,   chi2 += chi2_vtx.
/// C' = J C_theta J^T is never formed: E C' E^T = (E J) C_theta (E J)^T.
#[allow(clippy::too_many_arguments)]
fn accumulate_vertex<const D: usize>(
    planes: &[Plane],
    spec: &AlignSpec,
    wss: &mut [Workspace<D>],
    refs: &[crate::vertex::TrackRef<D>],
    vf: &crate::vertex::VertexFit<D>,
    local: bool,
    scratch: &mut RowDerivs,
    slot: &mut [i32],
    acc: &mut Accum,
) -> bool {
    let nt = wss.len();
    let m = vf.theta.len();
    // dr/dp of every row, before anything is added (a failure leaves acc untouched)
    let Some(all_ds) = refs.iter().map(crate::vertex::residual_derivs).collect::<Option<Vec<_>>>() else {
        return false;
    };
    if let (false, Some((cv, ub))) = (local, &vf.blocks) {
        // Billoir structure, C'_ij = U_i C_v U_j^T + delta_ij P_i:
        //   M = sum_i [track i with H C H^T + D_p (P_i - C_in,i) D_p^T] - Y C_v Y^T,
        //   b += E (p' - p),  with E = D_alpha^T V^-1 D_p and Y = sum_i E_i U_i (params x 3).
        let mut loc: Vec<usize> = Vec::new();
        let mut y: Vec<[f64; 3]> = Vec::new();
        for i in 0..nt {
            let ds = &all_ds[i];
            let (u, p) = &ub[i];
            let delta = p - refs[i].cin;
            accumulate_track_with(planes, spec, &mut wss[i], local, scratch, acc, Some((ds, &delta)));
            let dp = vf.p_new[i] - refs[i].p;
            for (a, &(sa, la)) in scratch.span.iter().enumerate() {
                if la == 0 {
                    continue;
                }
                let va = wss[i].chain.rows[a].v;
                let sb = ds[a].dot(&dp) / va;
                let du = u.transpose() * ds[a] / va; // (D_a U_i)^T / v_a
                for k in sa..sa + la {
                    let pidx = scratch.idx[k as usize] as usize;
                    let val = scratch.val[k as usize];
                    acc.b[pidx] += val * sb;
                    if slot[pidx] < 0 {
                        slot[pidx] = loc.len() as i32;
                        loc.push(pidx);
                        y.push([0.0; 3]);
                    }
                    let l = slot[pidx] as usize;
                    for c in 0..3 {
                        y[l][c] += val * du[c];
                    }
                }
            }
        }
        let ycv: Vec<[f64; 3]> = y.iter().map(|r| std::array::from_fn(|c| (0..3).map(|a| r[a] * cv[(a, c)]).sum())).collect();
        for (l1, &p1) in loc.iter().enumerate() {
            for (l2, &p2) in loc.iter().enumerate() {
                acc.add_m(p1, p2, -(ycv[l1][0] * y[l2][0] + ycv[l1][1] * y[l2][1] + ycv[l1][2] * y[l2][2]));
            }
        }
        for &pidx in &loc {
            slot[pidx] = -1;
        }
        acc.chi2 += vf.chi2;
        acc.ndf += vf.ndf as i64;
        return true;
    }
    let mut loc: Vec<usize> = Vec::new();
    // E rows per local parameter: D * nt columns
    let mut e: Vec<Vec<f64>> = Vec::new();
    let ok = true;
    for i in 0..nt {
        let ds = &all_ds[i];
        // (a track without derivatives adds its chi2 only; its hits still enter r')
        accumulate_track(planes, spec, &mut wss[i], local, scratch, acc);
        for (a, &(sa, la)) in scratch.span.iter().enumerate() {
            if la == 0 {
                continue;
            }
            let va = wss[i].chain.rows[a].v;
            for k in sa..sa + la {
                let pidx = scratch.idx[k as usize] as usize;
                if slot[pidx] < 0 {
                    slot[pidx] = loc.len() as i32;
                    loc.push(pidx);
                    e.push(vec![0.0; D * nt]);
                }
                let row = &mut e[slot[pidx] as usize];
                let w = scratch.val[k as usize] / va;
                for c in 0..D {
                    row[D * i + c] += w * ds[a][c];
                }
            }
        }
    }
    if ok {
        let nl = loc.len();
        let dp: Vec<Vecd<D>> = (0..nt).map(|i| vf.p_new[i] - refs[i].p).collect();
        for (l, &pidx) in loc.iter().enumerate() {
            let mut s = 0.0;
            for i in 0..nt {
                for c in 0..D {
                    s += e[l][D * i + c] * dp[i][c];
                }
            }
            acc.b[pidx] += s;
        }
        if !local && nl > 0 {
            // dense C' (mass constraint couples the tracks' momenta): EJ = sum_i E_i J_i (nl x m)
            let mut ej = nalgebra::DMatrix::<f64>::zeros(nl, m);
            let mut ecin = nalgebra::DMatrix::<f64>::zeros(nl, nl);
            for i in 0..nt {
                let ji = crate::vertex::jacobian::<D>(&vf.theta, i, vf.z0);
                let ei = nalgebra::DMatrix::<f64>::from_fn(nl, D, |l, c| e[l][D * i + c]);
                ej += &ei * &ji;
                let cin = nalgebra::DMatrix::<f64>::from_fn(D, D, |a, b| refs[i].cin[(a, b)]);
                ecin += &ei * cin * ei.transpose();
            }
            let corr = &ej * &vf.cov * ej.transpose();

            for (l1, &p1) in loc.iter().enumerate() {
                for (l2, &p2) in loc.iter().enumerate() {
                    acc.add_m(p1, p2, ecin[(l1, l2)] - corr[(l1, l2)]);
                }
            }
        }
        acc.chi2 += vf.chi2;
        acc.ndf += vf.ndf as i64;
    }
    for &pidx in &loc {
        slot[pidx] = -1;
    }
    ok
}

/// Per-row scratch for one track: the free parameters a row depends on.
#[derive(Clone, Debug, Default)]
pub struct RowDerivs {
    /// (start, len) into idx/val per chain row
    pub span: Vec<(u32, u32)>,
    pub idx: Vec<u32>,
    pub val: Vec<f64>,
    pub site: Vec<u32>,
}

/// Add one fitted track (in `ws`) to `acc`. `local`: drop the cross terms
/// between different sites (the 'local' method, for comparison).
/// Returns false if a derivative could not be formed (track parallel to a plane).
pub fn accumulate_track<const D: usize>(planes: &[Plane], spec: &AlignSpec, ws: &mut Workspace<D>, local: bool, scratch: &mut RowDerivs, acc: &mut Accum) -> bool {
    accumulate_track_with(planes, spec, ws, local, scratch, acc, None)
}

/// `accumulate_track`, with `extra` = (D_p rows, Delta): H C H^T_ab += D_a Delta D_b^T
/// for the rows of this track before M is formed (a vertex's same-track part).
#[allow(clippy::too_many_arguments)]
pub fn accumulate_track_with<const D: usize>(
    planes: &[Plane],
    spec: &AlignSpec,
    ws: &mut Workspace<D>,
    local: bool,
    scratch: &mut RowDerivs,
    acc: &mut Accum,
    extra: Option<(&[Vecd<D>], &crate::kalman::Matd<D>)>,
) -> bool {
    scratch.span.clear();
    scratch.idx.clear();
    scratch.val.clear();
    scratch.site.clear();
    let nr = ws.chain.rows.len();
    let mut any = false;
    for (s, site) in ws.sites.iter().enumerate() {
        let (ra, rb) = ws.chain.site_rows[s];
        if ra == rb {
            continue;
        }
        let al = spec.plane_alignable[site.plane];
        let mut dd = [[0.0; NDOF]; 2];
        let mut have = false;
        if al >= 0 {
            let pl = &planes[site.plane];
            let x = ws.sm.x[s];
            match derivative(pl, pl.kind.unwrap(), [x[0], x[1], x[2], x[3]], site.z, &spec.frame_origin[al as usize], &spec.frame_axes[al as usize], &mut dd) {
                Some(_) => have = true,
                None => return false,
            }
            acc.hits[al as usize] += 1;
        }
        for c in 0..(rb - ra) as usize {
            let start = scratch.idx.len() as u32;
            if have {
                // the rows of a site share one parameter list (the M blocks below are per
                // site pair): with several rows keep zeros too; a single row drops them
                let single = rb - ra == 1;
                for k in 0..NDOF {
                    let p = spec.par_index[al as usize][k];
                    if p >= 0 && !(single && dd[c][k] == 0.0) {
                        scratch.idx.push(p as u32);
                        scratch.val.push(dd[c][k]);
                        any = true;
                    }
                }
            }
            scratch.span.push((start, scratch.idx.len() as u32 - start));
            scratch.site.push(s as u32);
        }
    }
    acc.chi2 += ws.sm.chi2;
    acc.ndf += nr as i64 - D as i64;
    acc.tracks += 1;
    if !any {
        return true;
    }
    let res: Vec<f64> = (0..nr).map(|a| ws.residual(a, scratch.site[a] as usize).0).collect();
    ws.compute_hch();
    if let Some((dp, delta)) = extra {
        let t: Vec<Vecd<D>> = dp.iter().map(|d| delta * d).collect();
        for a in 0..nr {
            for b in 0..nr {
                ws.hch[a * nr + b] += dp[a].dot(&t[b]);
            }
        }
    }

    // b += D_a r_a / v_a
    for a in 0..nr {
        let (sa, la) = scratch.span[a];
        let va = ws.chain.rows[a].v;
        for i in sa..sa + la {
            acc.b[scratch.idx[i as usize] as usize] += scratch.val[i as usize] * res[a] / va;
        }
    }
    // M += D^T W D with W = V^-1 R V^-1, one 6x6 (at most) block per pair of sites:
    // B_12 = sum_{a in site 1, b in site 2} W_ab d_a d_b^T, scattered once.
    let mut groups: Vec<(usize, usize)> = Vec::new();
    let mut a = 0;
    while a < nr {
        let mut b = a + 1;
        while b < nr && scratch.site[b] == scratch.site[a] {
            b += 1;
        }
        if scratch.span[a].1 > 0 {
            groups.push((a, b));
        }
        a = b;
    }
    for (g1, &(a0, a1)) in groups.iter().enumerate() {
        let (s1, l1) = scratch.span[a0];
        let (s1, l1) = (s1 as usize, l1 as usize);
        for &(b0, b1) in &groups[g1..] {
            if local && scratch.site[b0] != scratch.site[a0] {
                continue;
            }
            let (s2, l2) = scratch.span[b0];
            let (s2, l2) = (s2 as usize, l2 as usize);
            let mut blk = [[0.0f64; NDOF]; NDOF];
            for ra in a0..a1 {
                let va = ws.chain.rows[ra].v;
                let da = &scratch.val[scratch.span[ra].0 as usize..][..l1];
                // t = sum_b W_ab d_b
                let mut t = [0.0f64; NDOF];
                for rb in b0..b1 {
                    let vb = ws.chain.rows[rb].v;
                    let w = if ra == rb { 1.0 / va } else { 0.0 } - ws.hch[ra * nr + rb] / (va * vb);
                    let db = &scratch.val[scratch.span[rb].0 as usize..][..l2];
                    for j in 0..l2 {
                        t[j] += w * db[j];
                    }
                }
                for i in 0..l1 {
                    for j in 0..l2 {
                        blk[i][j] += da[i] * t[j];
                    }
                }
            }
            let same = a0 == b0;
            for i in 0..l1 {
                let pi = scratch.idx[s1 + i] as usize;
                for j in 0..l2 {
                    let pj = scratch.idx[s2 + j] as usize;
                    acc.add_m(pi, pj, blk[i][j]);
                    if !same {
                        acc.add_m(pj, pi, blk[i][j]);
                    }
                }
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{measure, Bounds};

    fn rot(a: f64, b: f64, c: f64) -> Matrix3<f64> {
        nalgebra::Rotation3::from_euler_angles(a, b, c).into_inner()
    }

    /// The contract's move p' = o + Q (dR (Q^T (p - o)) + t) applied to a plane.
    fn moved(pl: &Plane, o: &Vector3<f64>, q: &Matrix3<f64>, d: &[f64; 6]) -> Plane {
        let dr = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), d[5]).into_inner()
            * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), d[4]).into_inner()
            * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), d[3]).into_inner();
        let t = Vector3::new(d[0], d[1], d[2]);
        let mut p = pl.clone();
        p.origin = o + q * (dr * (q.transpose() * (pl.origin - o)) + t);
        p.rot = q * dr * q.transpose() * pl.rot;
        p
    }

    #[test]
    fn derivatives_match_finite_differences_of_moved_planes() {
        let state = [7.0, 11.0, 0.15, 0.22];
        let z = 98.0;
        for kind in [MeasKind::Pixel, MeasKind::Strip, MeasKind::Radial, MeasKind::Azimuthal] {
            let pl = Plane::new(Vector3::new(0.5, -0.3, 100.0), rot(0.1, -0.2, 0.4), Some(kind), [0.01, 0.01], 0.0, Bounds::None);
            // frames: the plane's own (local), a global frame at another origin, a rotated one
            let frames = [(pl.origin, pl.rot), (Vector3::new(3.0, 1.0, 80.0), Matrix3::identity()), (Vector3::new(-2.0, 4.0, 120.0), rot(0.3, 0.1, -1.2))];
            for (o, q) in frames.iter() {
                let mut dd = [[0.0; NDOF]; 2];
                let nr = derivative(&pl, kind, state, z, o, q, &mut dd).unwrap();
                let h = |p: &Plane| {
                    let c = crate::geometry::cross(p, state[0], state[1], z, state[2], state[3]).unwrap();
                    let mut hv = [0.0; 2];
                    let mut dh = [[0.0; 4]; 2];
                    measure(kind, &c, &mut hv, &mut dh);
                    hv
                };
                for k in 0..NDOF {
                    let eps = 1e-6;
                    let mut dp = [0.0; 6];
                    dp[k] = eps;
                    let mut dm = [0.0; 6];
                    dm[k] = -eps;
                    let (hp, hm) = (h(&moved(&pl, o, q, &dp)), h(&moved(&pl, o, q, &dm)));
                    for r in 0..nr {
                        // r = m - h: dr/dalpha = -dh/dalpha
                        let fd = -(hp[r] - hm[r]) / (2.0 * eps);
                        assert!((fd - dd[r][k]).abs() < 1e-6 * (1.0 + fd.abs()), "{kind:?} dof {k} row {r}: fd {fd} vs {}", dd[r][k]);
                    }
                }
            }
        }
    }
}
