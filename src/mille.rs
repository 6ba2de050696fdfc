//! Millepede-II records: the linear model of a fitted track or vertex (`TrackModel`,
//! `VertexModel`) made explicit, one measurement per row, as pede reads it. The same
//! construction as `python/kfalign/mille.py` (`_track_linear`, `vertex_record`, the
//! reference its tests compare this with), here so that a vertex record costs about
//! what its accumulation costs: the local fit that moves the written point to the
//! minimum eliminates each track's own columns first (a block-arrow system) instead of
//! a dense solve over all of a vertex's few hundred local parameters.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use crate::alignment::derivative::NDOF;
use crate::alignment::TrackOutcome;
use crate::batch::{TrackModel, VertexModel};

/// An eigenvalue of Q below this fraction of its largest is not a kink direction
/// (`KINK_EIGEN_RTOL` in mille.py).
const KINK_EIGEN_RTOL: f64 = 1e-10;

/// A track's record as dense rows: residual, sigma, local derivatives (`local`, m x
/// n_local), the global labels (0: none) and derivatives.
#[derive(Clone, Debug, Default)]
pub struct Record {
    pub residual: Vec<f64>,
    pub sigma: Vec<f64>,
    pub local: DMatrix<f64>,
    pub glab: Vec<[i64; NDOF]>,
    pub gder: Vec<[f64; NDOF]>,
    pub chi2: f64,
}

/// A vertex's record with its local derivatives by row (a vertex row touches the
/// vertex's columns and its own track's, a few percent of the record's): row a has the
/// columns `col[ptr[a]..ptr[a + 1]]` (ascending) with values `val[..]`.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    pub residual: Vec<f64>,
    pub sigma: Vec<f64>,
    pub ptr: Vec<usize>,
    pub col: Vec<usize>,
    pub val: Vec<f64>,
    pub glab: Vec<[i64; NDOF]>,
    pub gder: Vec<[f64; NDOF]>,
    pub chi2: f64,
    /// largest |correction| of the local fit moved into the residuals
    pub local_correction: f64,
}

impl Rows {
    fn push_row(&mut self, entries: impl IntoIterator<Item = (usize, f64)>, res: f64, sig: f64, glab: [i64; NDOF], gder: [f64; NDOF]) {
        for (c, v) in entries {
            self.col.push(c);
            self.val.push(v);
        }
        self.ptr.push(self.col.len());
        self.residual.push(res);
        self.sigma.push(sig);
        self.glab.push(glab);
        self.gder.push(gder);
    }

    fn row(&self, a: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        (self.ptr[a]..self.ptr[a + 1]).map(move |e| (self.col[e], self.val[e]))
    }

    /// (reals, ints) of the measurements interleaved as in a record, zeros suppressed
    /// after rounding to the record's precision (`TrackRecord.encoded`); `label[c]` is
    /// column c's 1-based local label.
    pub fn encoded(&self, double: bool, label: &[i32]) -> (Vec<f64>, Vec<i32>) {
        let round = |v: f64| if double { v } else { v as f32 as f64 };
        let m = self.residual.len();
        let (mut reals, mut ints) = (Vec::with_capacity(self.col.len() + 4 * m), Vec::with_capacity(self.col.len() + 4 * m));
        for a in 0..m {
            reals.push(round(self.residual[a]));
            ints.push(0);
            for (c, v) in self.row(a) {
                let v = round(v);
                if v != 0.0 {
                    reals.push(v);
                    ints.push(label[c]);
                }
            }
            reals.push(round(self.sigma[a]));
            ints.push(0);
            for k in 0..NDOF {
                let v = round(self.gder[a][k]);
                if self.glab[a][k] > 0 && v != 0.0 {
                    reals.push(v);
                    ints.push(self.glab[a][k] as i32);
                }
            }
        }
        (reals, ints)
    }
}

fn mat(v: &[f64], r: usize, c: usize) -> DMatrix<f64> {
    DMatrix::from_row_slice(r, c, v)
}

/// The kink directions of a process noise Q: (unit eigenvectors, sqrt of the
/// eigenvalues), in ascending eigenvalue order, those above the tolerance. None for a Q
/// that is not finite or whose eigen-decomposition does not converge (bounded: a NaN
/// must not spin the QR iteration).
fn kink_directions(q: &DMatrix<f64>) -> Option<Vec<(DVector<f64>, f64)>> {
    if !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    let e = SymmetricEigen::try_new((q + q.transpose()) * 0.5, f64::EPSILON, 1000)?;
    let mut order: Vec<usize> = (0..e.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let lmax = e.eigenvalues.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    Some(
        order
            .into_iter()
            .filter(|&i| lmax > 0.0 && e.eigenvalues[i] > KINK_EIGEN_RTOL * lmax)
            .map(|i| (e.eigenvectors.column(i).into_owned(), e.eigenvalues[i].sqrt()))
            .collect(),
    )
}

/// The record of one fitted track and J_s = dx_s / d(local parameters) per site (the
/// columns: x_0, then the kinks in transport order). None on a non-finite Q.
pub fn track_linear(m: &TrackModel) -> Option<(Record, Vec<DMatrix<f64>>)> {
    let d = m.d;
    let n = m.site_z.len();
    let x: Vec<DVector<f64>> = (0..n).map(|s| DVector::from_column_slice(&m.states[s * d..(s + 1) * d])).collect();
    let mut kinks: Vec<(usize, DVector<f64>, f64, f64)> = Vec::new(); // (transport, u, sqrt(lambda), z)
    for s in 0..n.saturating_sub(1) {
        let f = mat(&m.f[s * d * d..(s + 1) * d * d], d, d);
        let q = mat(&m.q[s * d * d..(s + 1) * d * d], d, d);
        let w = &x[s + 1] - &f * &x[s] - DVector::from_column_slice(&m.b[s * d..(s + 1) * d]);
        for (u, sq) in kink_directions(&q)? {
            let z = u.dot(&w) / sq;
            kinks.push((s, u, sq, z));
        }
    }
    let nk = kinks.len();
    let nloc = d + nk;
    // J_0 = [1, 0]; J_{s+1} = F_s J_s + the kink columns of transport s
    let mut jac = Vec::with_capacity(n);
    let mut j0 = DMatrix::<f64>::zeros(d, nloc);
    j0.view_mut((0, 0), (d, d)).fill_with_identity();
    jac.push(j0);
    let mut k = 0;
    for s in 0..n.saturating_sub(1) {
        let f = mat(&m.f[s * d * d..(s + 1) * d * d], d, d);
        let used = d + k; // columns of J_s that can be non-zero
        let mut next = DMatrix::<f64>::zeros(d, nloc);
        let prod = &f * jac[s].columns(0, used);
        next.columns_mut(0, used).copy_from(&prod);
        while k < nk && kinks[k].0 == s {
            let (_, u, sq, _) = &kinks[k];
            next.column_mut(d + k).copy_from(&(u * *sq));
            k += 1;
        }
        jac.push(next);
    }
    let nr = m.var.len();
    let rows = nr + nk;
    let mut local = DMatrix::<f64>::zeros(rows, nloc);
    let mut res = Vec::with_capacity(rows);
    let mut sig = Vec::with_capacity(rows);
    let mut glab = Vec::with_capacity(rows);
    let mut gder = Vec::with_capacity(rows);
    let mut key = Vec::with_capacity(rows); // per site: its hit rows, then the kinks after it
    for a in 0..nr {
        let s = m.row_site[a] as usize;
        let h = DVector::from_column_slice(&m.h[a * d..(a + 1) * d]);
        local.row_mut(a).copy_from(&(h.transpose() * &jac[s]));
        res.push(m.residual[a]);
        sig.push(m.var[a].sqrt());
        let mut gl = [0i64; NDOF];
        let mut gd = [0.0; NDOF];
        for c in 0..NDOF {
            let ix = m.dalpha_index[a * NDOF + c];
            if ix >= 0 {
                gl[c] = ix + 1;
                gd[c] = -m.dalpha[a * NDOF + c];
            }
        }
        glab.push(gl);
        gder.push(gd);
        key.push(2 * s);
    }
    for (c, (s, _, _, z)) in kinks.iter().enumerate() {
        local[(nr + c, d + c)] = 1.0;
        res.push(-z);
        sig.push(1.0);
        glab.push([0; NDOF]);
        gder.push([0.0; NDOF]);
        key.push(2 * s + 1);
    }
    let mut order: Vec<usize> = (0..rows).collect();
    order.sort_by_key(|&i| key[i]); // stable
    let chi2 = res.iter().zip(&sig).map(|(r, s)| (r / s) * (r / s)).sum();
    let rec = Record {
        residual: order.iter().map(|&i| res[i]).collect(),
        sigma: order.iter().map(|&i| sig[i]).collect(),
        local: DMatrix::from_fn(rows, nloc, |r, c| local[(order[r], c)]),
        glab: order.iter().map(|&i| glab[i]).collect(),
        gder: order.iter().map(|&i| gder[i]).collect(),
        chi2,
    };
    Some((rec, jac))
}

/// L with L L^T = Q over Q's kink directions (D x n).
fn kink_factor(q: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let dirs = kink_directions(q)?;
    let mut l = DMatrix::<f64>::zeros(q.nrows(), dirs.len());
    for (c, (u, sq)) in dirs.iter().enumerate() {
        l.column_mut(c).copy_from(&(u * *sq));
    }
    Some(l)
}

/// The record of one accepted vertex (`vertex_record` in mille.py): per track its
/// material kinks between the vertex and its reference site, then its own rows; then
/// the beam spot (`bs`: centre and W with W^T W = cov^-1). Returns the rows and each
/// column's local label (0: a column the mass constraint eliminated). None when a
/// track has no derivatives, or on a singular block.
pub fn vertex_record(vm: &VertexModel, bs: Option<([f64; 2], [[f64; 2]; 2])>) -> Option<(Rows, Vec<i32>)> {
    let d = vm.d;
    let k = d - 2;
    let theta = &vm.theta;
    let mut rows = Rows { ptr: vec![0], ..Default::default() };
    let mut ncol = 3;
    let mut tcol: Vec<usize> = vec![0, 1, 2]; // the record column of each theta component
    let mut own = Vec::new(); // per track: its rows and its own columns (first, end)
    let mut kink_at = 0;
    for (i, &t) in vm.vertex_tracks.iter().enumerate() {
        let (info, m) = &vm.tracks[t as usize];
        if info.0 != TrackOutcome::Ok {
            return None; // no derivatives: its model is partial
        }
        let (rec, jac) = track_linear(m.as_ref()?)?;
        let nloc = rec.local.ncols();
        // x_r = Phi_r x_0 + J_r,z z: x_0 from the reference state and the track's own kinks
        let jr = &jac[vm.ref_site[i] as usize];
        let tx = jr.columns(0, d).into_owned().try_inverse()?;
        let tz = -(&tx * jr.columns(d, nloc - d));
        let ftot = mat(&vm.f_tot[i * d * d..(i + 1) * d * d], d, d).try_inverse()?;
        // the measurements' derivative w.r.t. p_i (the state at z0)
        let a0 = rec.local.columns(0, d);
        let x = &a0 * &tx * ftot;
        let mut ls = Vec::new();
        while kink_at < vm.kink_track.len() && vm.kink_track[kink_at] == i as i64 {
            let g = mat(&vm.kink_g[kink_at * d * d..(kink_at + 1) * d * d], d, d);
            let q = mat(&vm.kink_q[kink_at * d * d..(kink_at + 1) * d * d], d, d);
            ls.push(g * kink_factor(&q)?);
            kink_at += 1;
        }
        let nmat: usize = ls.iter().map(|l| l.ncols()).sum();
        let c0 = ncol;
        tcol.extend(c0..c0 + k);
        let r0 = rows.residual.len();
        // the material kinks' pseudo-measurements (z = 0 at the written point, sigma 1)
        for c in 0..nmat {
            rows.push_row([(c0 + k + c, 1.0)], 0.0, 1.0, [0; NDOF], [0.0; NDOF]);
        }
        // p_i = h(v, q_i) linearised at the fitted vertex: the written point has p_i = p_i'
        let jv = &x * mat(&vm.dp_dv[i * d * 3..(i + 1) * d * 3], d, 3);
        let jq = &x * mat(&vm.dp_dq[i * d * k..(i + 1) * d * k], d, k);
        let mut xl = DMatrix::<f64>::zeros(x.nrows(), nmat);
        let mut cm = 0;
        for l in &ls {
            xl.columns_mut(cm, l.ncols()).copy_from(&(-(&x * l)));
            cm += l.ncols();
        }
        let ownl = rec.local.columns(d, nloc - d) + &a0 * &tz;
        let dp = DVector::from_fn(d, |c, _| vm.p_new[i * d + c] - vm.ref_p[i * d + c]);
        let xdp = &x * dp;
        for a in 0..rec.residual.len() {
            let entries = (0..3)
                .map(|c| (c, jv[(a, c)]))
                .chain((0..k).map(|c| (c0 + c, jq[(a, c)])))
                .chain((0..nmat).map(|c| (c0 + k + c, xl[(a, c)])))
                .chain((0..nloc - d).map(|c| (c0 + k + nmat + c, ownl[(a, c)])))
                .filter(|e| e.1 != 0.0);
            rows.push_row(entries, rec.residual[a] - xdp[a], rec.sigma[a], rec.glab[a], rec.gder[a]);
        }
        ncol += k + nmat + nloc - d;
        let first = if vm.mass.is_some() { c0 + k } else { c0 }; // with a mass constraint the q_i are shared
        own.push((r0, rows.residual.len(), first, ncol));
    }
    if let Some((c, w)) = bs {
        // whitened beam-spot measurements of (v_x, v_y): W (b - v)
        for wa in w {
            let r = wa[0] * (c[0] - theta[0]) + wa[1] * (c[1] - theta[1]);
            rows.push_row([(0, wa[0]), (1, wa[1])].into_iter().filter(|e| e.1 != 0.0), r, 1.0, [0; NDOF], [0.0; NDOF]);
        }
    }
    let mut label: Vec<i32> = (1..=ncol as i32).collect();
    if let Some((_, g)) = &vm.mass {
        eliminate_mass_column(&mut rows, g, &vm.theta_cov, &tcol, &mut label);
    }
    let u = local_minimum(&rows, ncol, &own)?;
    let mut chi2 = 0.0;
    for a in 0..rows.residual.len() {
        let fit: f64 = rows.row(a).map(|(c, v)| v * u[c]).sum();
        rows.residual[a] -= fit;
        chi2 += (rows.residual[a] / rows.sigma[a]).powi(2);
    }
    rows.chi2 = chi2;
    rows.local_correction = u.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    Some((rows, label))
}

/// The exact mass constraint linearised at the fitted vertex, where it holds:
/// g . dtheta = 0. The theta component best determined by it (largest |g_j| sigma_j) is
/// eliminated, dtheta_j = -sum_{l != j} g_l dtheta_l / g_j: its column's entries move to
/// the other theta columns, and the column loses its label.
fn eliminate_mass_column(rows: &mut Rows, g: &[f64], cov: &[f64], tcol: &[usize], label: &mut [i32]) {
    let nt = g.len();
    let score = |j: usize| g[j].abs() * cov[j * nt + j].abs().sqrt();
    let j = (0..nt).fold(0, |b, c| if score(c) > score(b) { c } else { b });
    let cj = tcol[j];
    let mut out = Rows { ptr: vec![0], ..Default::default() };
    let mut dense = vec![0.0; label.len()];
    for a in 0..rows.residual.len() {
        let vj = rows.row(a).find(|e| e.0 == cj).map_or(0.0, |e| e.1);
        let entries: Vec<(usize, f64)> = if vj == 0.0 {
            rows.row(a).collect()
        } else {
            let mut touched: Vec<usize> = rows.row(a).map(|e| e.0).filter(|&c| c != cj).collect();
            for (c, v) in rows.row(a) {
                dense[c] = v;
            }
            for (l, &tc) in tcol.iter().enumerate() {
                if l != j && g[l] != 0.0 {
                    if dense[tc] == 0.0 {
                        touched.push(tc);
                    }
                    dense[tc] -= vj * g[l] / g[j];
                }
            }
            touched.sort_unstable();
            touched.dedup();
            let e = touched.iter().map(|&c| (c, dense[c])).collect();
            for (c, _) in rows.row(a) {
                dense[c] = 0.0;
            }
            for &c in &touched {
                dense[c] = 0.0;
            }
            e
        };
        out.push_row(entries, rows.residual[a], rows.sigma[a], rows.glab[a], rows.gder[a]);
    }
    *rows = out;
    label[cj] = 0;
    for l in label.iter_mut().skip(cj + 1) {
        *l -= 1;
    }
}

/// One track's block of the local normal equations: A (own x own), its right-hand
/// side, and C (own x shared).
struct Block {
    c0: usize,
    a: DMatrix<f64>,
    r: DVector<f64>,
    c: DMatrix<f64>,
}

/// Row a's terms into the shared part (s, rb) and, for a track's row, its block
/// (`buf`: two scratch lists, the row's shared and own entries).
#[allow(clippy::too_many_arguments)]
fn add_row(rows: &Rows, a: usize, is_own: &[bool], shared_ix: &[usize], s: &mut DMatrix<f64>, rb: &mut DVector<f64>, blk: Option<&mut Block>, buf: &mut (Vec<(usize, f64)>, Vec<(usize, f64)>)) {
    let w = 1.0 / (rows.sigma[a] * rows.sigma[a]);
    let z = rows.residual[a];
    let (b_e, o_e) = (&mut buf.0, &mut buf.1);
    b_e.clear();
    o_e.clear();
    for (c, v) in rows.row(a) {
        if is_own[c] {
            o_e.push((c, v));
        } else {
            b_e.push((shared_ix[c], v));
        }
    }
    for &(i, vi) in b_e.iter() {
        rb[i] += w * vi * z;
        for &(j, vj) in b_e.iter() {
            s[(i, j)] += w * vi * vj;
        }
    }
    if let Some(b) = blk {
        for &(ci, vi) in o_e.iter() {
            let i = ci - b.c0;
            b.r[i] += w * vi * z;
            for &(cj, vj) in o_e.iter() {
                b.a[(i, cj - b.c0)] += w * vi * vj;
            }
            for &(j, vj) in b_e.iter() {
                b.c[(i, j)] += w * vi * vj;
            }
        }
    }
}

/// The minimum u of sum_a ((res_a - row_a . u) / sig_a)^2 (u over all `ncol` columns, 0
/// for an eliminated one): each track's own columns (`own`: its rows r0..r1, columns
/// c0..c1) appear only in its rows, so they are eliminated per track, and the shared
/// columns (the vertex's, and the q_i under a mass constraint) solved by their Schur
/// complement.
fn local_minimum(rows: &Rows, ncol: usize, own: &[(usize, usize, usize, usize)]) -> Option<DVector<f64>> {
    let mut is_own = vec![false; ncol];
    for &(_, _, c0, c1) in own {
        is_own[c0..c1].iter_mut().for_each(|x| *x = true);
    }
    let mut seen = vec![false; ncol];
    for &c in &rows.col {
        seen[c] = true;
    }
    let shared: Vec<usize> = (0..ncol).filter(|&c| seen[c] && !is_own[c]).collect();
    let mut shared_ix = vec![usize::MAX; ncol];
    for (i, &c) in shared.iter().enumerate() {
        shared_ix[c] = i;
    }
    let nb = shared.len();
    let mut s = DMatrix::<f64>::zeros(nb, nb);
    let mut rb = DVector::<f64>::zeros(nb);
    let mut solved = Vec::with_capacity(own.len());
    let mut buf = (Vec::new(), Vec::new());
    let mut end = 0;
    for &(r0, r1, c0, c1) in own {
        let n = c1 - c0;
        let mut b = Block { c0, a: DMatrix::zeros(n, n), r: DVector::zeros(n), c: DMatrix::zeros(n, nb) };
        for a in r0..r1 {
            add_row(rows, a, &is_own, &shared_ix, &mut s, &mut rb, Some(&mut b), &mut buf);
        }
        end = r1;
        let ch = b.a.cholesky()?;
        let (ainv_c, ainv_r) = (ch.solve(&b.c), ch.solve(&b.r));
        s -= b.c.transpose() * &ainv_c;
        rb -= b.c.transpose() * &ainv_r;
        solved.push((c0, ainv_c, ainv_r));
    }
    for a in end..rows.residual.len() {
        add_row(rows, a, &is_own, &shared_ix, &mut s, &mut rb, None, &mut buf);
    }
    let ub = if nb > 0 { s.lu().solve(&rb)? } else { DVector::zeros(0) };
    let mut u = DVector::<f64>::zeros(ncol);
    for (i, &c) in shared.iter().enumerate() {
        u[c] = ub[i];
    }
    for (c0, ainv_c, ainv_r) in solved {
        let uo = ainv_r - ainv_c * &ub;
        for (i, v) in uo.iter().enumerate() {
            u[c0 + i] = *v;
        }
    }
    Some(u)
}
