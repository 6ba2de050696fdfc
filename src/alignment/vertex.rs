//! The tracks of an accepted vertex accumulated as one object (theory section 6):
//! the vertex constraint applied without refitting the tracks.

use super::normal::Accum;
use super::track::{accumulate_track_with, RowDerivs};
use super::AlignSpec;
use crate::fit::Workspace;
use crate::kalman::Vecd;

/// The moving-scatterer term of the material between a track and its vertex into b.
fn vertex_kinks<const D: usize>(det: &crate::geometry::Detector, spec: &AlignSpec, r: &crate::vertex::TrackRef<D>, dp: &Vecd<D>, acc: &mut Accum) {
    let b = &mut acc.b;
    // a failure (a kink plane parallel to the track) leaves the term out, as for a track
    let _ = crate::scatterers::vertex_kink_terms(&det.planes, det.field.as_ref(), spec, r, dp, spec.gradient, &mut |p, extra, expect| b[p] += extra - expect);
}

/// Accumulate the tracks of an accepted vertex as one object: per track its own
/// contribution, plus the vertex's (theory section 6): with E = D_alpha^T V^-1 D_p
/// (alignment parameters x the tracks' reference states),
///   b += E (p' - p),   M -= E (C' - blockdiag C_in) E^T,   chi2 += chi2_vtx.
/// C' = J C_theta J^T is never formed: E C' E^T = (E J) C_theta (E J)^T.
#[allow(clippy::too_many_arguments)]
pub(crate) fn accumulate_vertex<const D: usize>(
    det: &crate::geometry::Detector,
    spec: &AlignSpec,
    wss: &mut [Workspace<D>],
    refs: &[crate::vertex::TrackRef<D>],
    vf: &crate::vertex::VertexFit<D>,
    local: bool,
    scratch: &mut RowDerivs,
    slot: &mut [i32],
    acc: &mut Accum,
) -> bool {
    // dr/dp of every row, before anything is added (a failure leaves acc untouched)
    let Some(all_ds) = refs.iter().map(crate::vertex::residual_derivs).collect::<Option<Vec<_>>>() else {
        return false;
    };
    match (local, &vf.blocks) {
        (false, Some((cv, ub))) => billoir(det, spec, wss, refs, vf, &all_ds, cv, ub, scratch, slot, acc),
        _ => dense(det, spec, wss, refs, vf, &all_ds, local, scratch, slot, acc),
    }
}

/// The moving kinks' columns of a track's rows (theory 8.1: row a's derivative along a
/// kink's parameter j gains kappa_a dz_j) projected on its reference state:
/// `put(parameter, dz_j sum_a (V^-1 kappa)_a dr_a/dp)`, from the kinks `kink_hessian`
/// formed at the track's own states (none with the fixed gradient).
fn kink_columns<const D: usize>(ws: &Workspace<D>, ds: &[Vecd<D>], mut put: impl FnMut(usize, Vecd<D>)) {
    let kh = &ws.ms.kh;
    for (m, &(_, pi, dv, l)) in kh.moving.iter().enumerate() {
        let mut s = Vecd::<D>::zeros();
        for (a, d) in ds.iter().enumerate().take(ws.chain.rows.len()) {
            s += d * kh.wk(a, m);
        }
        for j in 0..l {
            put(pi[j] as usize, s * dv[j]);
        }
    }
}

/// (C) of theory 8.2 across the tracks of a vertex: the residuals' mean of track i has,
/// besides its own terms, -H_i sum_{j != i} C'(i, j) u_j, with the cross covariance of
/// the vertex-updated states C'(i, j)_sb = L_i,s G_i^T C_p'(i, j) G_j L_j,b^T (G = C_in^-1
/// F), i.e. -h_a L_i,s z_i with z_i = G_i^T sum_{j != i} C_p'(i, j) G_j xi_j, xi_j =
/// sum_b L_j,b^T u_j,b (`Scratch::xi`). b takes r - E[r], so per track the map
/// q_p = sum_a E_a,p (L_i,s(a)^T h_a) with E = V^-1 D is kept and b_p += q_p . z_i once
/// every xi is known.
struct Cross<const D: usize> {
    /// per track: G_i, G_i xi_i, and its (parameter, q_p)
    g: Vec<crate::kalman::Matd<D>>,
    gxi: Vec<Vecd<D>>,
    q: Vec<Vec<(usize, Vecd<D>)>>,
}

#[cfg(test)]
thread_local! {
    /// Tests: whether the other tracks' (C) terms are added (`Cross`).
    pub(crate) static CROSS_TERMS: std::cell::Cell<bool> = const { std::cell::Cell::new(true) };
}

impl<const D: usize> Cross<D> {
    fn new(spec: &AlignSpec, nt: usize) -> Option<Self> {
        #[cfg(test)]
        if !CROSS_TERMS.with(|c| c.get()) {
            return None;
        }
        (spec.gradient == crate::scatterers::Gradient::Marginal && nt > 1).then(|| Cross { g: Vec::new(), gxi: Vec::new(), q: Vec::new() })
    }

    /// After track i's accumulation (its rows' derivatives in `scratch`).
    fn track(&mut self, ws: &Workspace<D>, r: &crate::vertex::TrackRef<D>, scratch: &RowDerivs) {
        let mut q = Vec::new();
        let (mut g, mut gxi) = (crate::kalman::Matd::<D>::zeros(), Vecd::<D>::zeros());
        if let (Some((lv, xi)), Some(gi)) = (ws.ms.vertex_curvature(), crate::kalman::spd_solve(&r.cin, &r.f_tot)) {
            g = gi;
            gxi = xi.map_or_else(Vecd::<D>::zeros, |xi| gi * xi);
            for (a, &(sa, la)) in scratch.span.iter().enumerate() {
                let row = &ws.chain.rows[a];
                let hl = lv[scratch.site[a] as usize].tr_mul(&row.h) / row.v;
                q.extend((sa..sa + la).map(|k| (scratch.idx[k as usize] as usize, hl * scratch.for_b(k as usize))));
            }
        }
        self.g.push(g);
        self.gxi.push(gxi);
        self.q.push(q);
    }

    /// b_p += q_p . z_i, with `others(i)` = sum_{j != i} C_p'(i, j) G_j xi_j.
    fn add(&self, b: &mut [f64], others: impl Fn(usize) -> Vecd<D>) {
        if self.gxi.iter().all(|v| v.iter().all(|&x| x == 0.0)) {
            return;
        }
        for (i, q) in self.q.iter().enumerate() {
            let z = self.g[i].tr_mul(&others(i));
            for (p, qp) in q {
                b[*p] += qp.dot(&z);
            }
        }
    }
}

/// Billoir structure, C'_ij = U_i C_v U_j^T + delta_ij P_i (no mass constraint).
#[allow(clippy::too_many_arguments)]
fn billoir<const D: usize>(
    det: &crate::geometry::Detector,
    spec: &AlignSpec,
    wss: &mut [Workspace<D>],
    refs: &[crate::vertex::TrackRef<D>],
    vf: &crate::vertex::VertexFit<D>,
    all_ds: &[Vec<Vecd<D>>],
    cv: &nalgebra::Matrix3<f64>,
    ub: &[(nalgebra::SMatrix<f64, D, 3>, crate::kalman::Matd<D>)],
    scratch: &mut RowDerivs,
    slot: &mut [i32],
    acc: &mut Accum,
) -> bool {
    let nt = wss.len();
    let local = false;
    // Billoir structure, C'_ij = U_i C_v U_j^T + delta_ij P_i:
    //   M = sum_i [track i with H C H^T + D_p (P_i - C_in,i) D_p^T] - Y C_v Y^T,
    //   b += E (p' - p),  with E = D_alpha^T V^-1 D_p and Y = sum_i E_i U_i (params x 3).
    let mut loc: Vec<usize> = Vec::new();
    let mut y: Vec<[f64; 3]> = Vec::new();
    let mut cross = Cross::new(spec, nt);
    for i in 0..nt {
        let ds = &all_ds[i];
        let (u, p) = &ub[i];
        let delta = p - refs[i].cin;
        let dp = vf.p_new[i] - refs[i].p;
        let cp = crate::vertex::updated_cov(vf, i, i);
        wss[i].ms.clear_vertex();
        accumulate_track_with(det, spec, &mut wss[i], local, scratch, acc, Some((ds, &delta)), Some((&refs[i], &dp, &cp)));
        if let Some(c) = &mut cross {
            c.track(&wss[i], &refs[i], scratch);
        }
        vertex_kinks(det, spec, &refs[i], &dp, acc);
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
                acc.b[pidx] += scratch.for_b(k as usize) * sb;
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
        // the moving kinks' columns K of the rows (theory 8.1) in Y too: kink m adds
        // dz_j sum_a (V^-1 kappa_m)_a (D_a U_i) to its parameters' rows
        kink_columns(&wss[i], ds, |pidx, w| {
            if slot[pidx] < 0 {
                slot[pidx] = loc.len() as i32;
                loc.push(pidx);
                y.push([0.0; 3]);
            }
            let yu = u.tr_mul(&w);
            for c in 0..3 {
                y[slot[pidx] as usize][c] += yu[c];
            }
        });
    }
    if let Some(c) = &cross {
        // sum_{j != i} C'_ij g_j = U_i C_v (sum_j U_j^T g_j - U_i^T g_i)
        let ug: Vec<nalgebra::Vector3<f64>> = (0..nt).map(|j| ub[j].0.tr_mul(&c.gxi[j])).collect();
        let tot: nalgebra::Vector3<f64> = ug.iter().sum();
        c.add(&mut acc.b, |i| ub[i].0 * (cv * (tot - ug[i])));
    }
    let ycv: Vec<[f64; 3]> = y.iter().map(|r| std::array::from_fn(|c| (0..3).map(|a| r[a] * cv[(a, c)]).sum())).collect();
    acc.add_sym(&loc, |l1, l2| -(ycv[l1][0] * y[l2][0] + ycv[l1][1] * y[l2][1] + ycv[l1][2] * y[l2][2]));
    for &pidx in &loc {
        slot[pidx] = -1;
    }
    acc.chi2 += vf.chi2;
    acc.ndf += vf.ndf as i64;
    true
}

/// The dense C' (a mass constraint couples the tracks' momenta), or the local method.
#[allow(clippy::too_many_arguments)]
fn dense<const D: usize>(
    det: &crate::geometry::Detector,
    spec: &AlignSpec,
    wss: &mut [Workspace<D>],
    refs: &[crate::vertex::TrackRef<D>],
    vf: &crate::vertex::VertexFit<D>,
    all_ds: &[Vec<Vecd<D>>],
    local: bool,
    scratch: &mut RowDerivs,
    slot: &mut [i32],
    acc: &mut Accum,
) -> bool {
    let nt = wss.len();
    let m = vf.theta.len();
    let mut loc: Vec<usize> = Vec::new();
    // E rows per local parameter: D * nt columns
    let mut e: Vec<Vec<f64>> = Vec::new();
    let ok = true;
    let mut cross = Cross::new(spec, nt);
    for i in 0..nt {
        let ds = &all_ds[i];
        // (a track without derivatives adds its chi2 only; its hits still enter r')
        let dp = vf.p_new[i] - refs[i].p;
        let cp = crate::vertex::updated_cov(vf, i, i);
        wss[i].ms.clear_vertex();
        accumulate_track_with(det, spec, &mut wss[i], local, scratch, acc, None, Some((&refs[i], &dp, &cp)));
        if let Some(c) = &mut cross {
            c.track(&wss[i], &refs[i], scratch);
        }
        vertex_kinks(det, spec, &refs[i], &dp, acc);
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
                acc.b[pidx] += scratch.for_b(k as usize) / va * ds[a].dot(&dp);
            }
        }
        // (the local method forms no moving kinks: nothing to add there)
        kink_columns(&wss[i], ds, |pidx, w| {
            if slot[pidx] < 0 {
                slot[pidx] = loc.len() as i32;
                loc.push(pidx);
                e.push(vec![0.0; D * nt]);
            }
            let row = &mut e[slot[pidx] as usize];
            for c in 0..D {
                row[D * i + c] += w[c];
            }
        });
    }
    // the tracks' Jacobians J_i = dp_i/dtheta, for the cross terms and for C'
    let js: Vec<nalgebra::DMatrix<f64>> = if cross.is_some() || (!local && !loc.is_empty()) {
        (0..nt).map(|i| crate::vertex::jacobian::<D>(&vf.theta, i, vf.z0)).collect()
    } else {
        Vec::new()
    };
    if let Some(c) = &cross {
        // sum_{j != i} C_p'(i, j) g_j = J_i cov (sum_j J_j^T g_j - J_i^T g_i)
        let jg: Vec<nalgebra::DVector<f64>> = (0..nt).map(|j| js[j].tr_mul(&nalgebra::DVector::from_column_slice(c.gxi[j].as_slice()))).collect();
        let tot = jg.iter().fold(nalgebra::DVector::<f64>::zeros(m), |a, v| a + v);
        c.add(&mut acc.b, |i| Vecd::<D>::from_column_slice((&js[i] * (&vf.cov * (&tot - &jg[i]))).as_slice()));
    }
    if ok {
        let nl = loc.len();
        if !local && nl > 0 {
            // dense C' (mass constraint couples the tracks' momenta): EJ = sum_i E_i J_i (nl x m)
            let mut ej = nalgebra::DMatrix::<f64>::zeros(nl, m);
            let mut ecin = nalgebra::DMatrix::<f64>::zeros(nl, nl);
            for (i, ji) in js.iter().enumerate() {
                let ei = nalgebra::DMatrix::<f64>::from_fn(nl, D, |l, c| e[l][D * i + c]);
                ej += &ei * ji;
                let cin = nalgebra::DMatrix::<f64>::from_fn(D, D, |a, b| refs[i].cin[(a, b)]);
                ecin += &ei * cin * ei.transpose();
            }
            let corr = &ej * &vf.cov * ej.transpose();

            acc.add_sym(&loc, |l1, l2| ecin[(l1, l2)] - corr[(l1, l2)]);
        }
        acc.chi2 += vf.chi2;
        acc.ndf += vf.ndf as i64;
    }
    for &pidx in &loc {
        slot[pidx] = -1;
    }
    ok
}
