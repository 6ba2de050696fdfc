//! Millepede-II records: the linear model of a fitted track or vertex (`TrackModel`,
//! `VertexModel`) made explicit, one measurement per row, as pede reads it. The same
//! construction as `python/kfalign/mille.py` (`_track_linear`, `vertex_record`, the
//! reference its tests compare this with), here so that a vertex record costs about
//! what its accumulation costs: the local fit that moves the written point to the
//! minimum eliminates each track's own columns first (a block-arrow system) instead of
//! a dense solve over all of a vertex's few hundred local parameters.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use crate::alignment::derivative::NDOF;
use crate::batch::{TrackModel, VertexModel};

/// An eigenvalue of Q below this fraction of its largest is not a kink direction
/// (`KINK_EIGEN_RTOL` in mille.py).
const KINK_EIGEN_RTOL: f64 = 1e-10;

/// One record as dense rows: residual, sigma, local derivatives (`local`, m x n_local),
/// the global labels (0: none) and derivatives, and which track each row belongs to.
#[derive(Clone, Debug, Default)]
pub struct Record {
    pub residual: Vec<f64>,
    pub sigma: Vec<f64>,
    pub local: DMatrix<f64>,
    pub glab: Vec<[i64; NDOF]>,
    pub gder: Vec<[f64; NDOF]>,
    pub chi2: f64,
    /// largest |correction| of the local fit moved into the residuals
    pub local_correction: f64,
}

impl Record {
    /// (reals, ints) of the measurements interleaved as in a record, zeros suppressed
    /// after rounding to the record's precision (`TrackRecord.encoded`).
    pub fn encoded(&self, double: bool) -> (Vec<f64>, Vec<i32>) {
        let round = |v: f64| if double { v } else { v as f32 as f64 };
        let (m, nl) = self.local.shape();
        let (mut reals, mut ints) = (Vec::with_capacity(m * 16), Vec::with_capacity(m * 16));
        for a in 0..m {
            reals.push(round(self.residual[a]));
            ints.push(0);
            for c in 0..nl {
                let v = round(self.local[(a, c)]);
                if v != 0.0 {
                    reals.push(v);
                    ints.push(c as i32 + 1);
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
/// eigenvalues), in ascending eigenvalue order, those above the tolerance.
fn kink_directions(q: &DMatrix<f64>) -> Vec<(DVector<f64>, f64)> {
    let e = SymmetricEigen::new((q + q.transpose()) * 0.5);
    let mut order: Vec<usize> = (0..e.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let lmax = e.eigenvalues.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    order
        .into_iter()
        .filter(|&i| lmax > 0.0 && e.eigenvalues[i] > KINK_EIGEN_RTOL * lmax)
        .map(|i| (e.eigenvectors.column(i).into_owned(), e.eigenvalues[i].sqrt()))
        .collect()
}

/// The record of one fitted track and J_s = dx_s / d(local parameters) per site (the
/// columns: x_0, then the kinks in transport order).
pub fn track_linear(m: &TrackModel) -> (Record, Vec<DMatrix<f64>>) {
    let d = m.d;
    let n = m.site_z.len();
    let x: Vec<DVector<f64>> = (0..n).map(|s| DVector::from_column_slice(&m.states[s * d..(s + 1) * d])).collect();
    let mut kinks: Vec<(usize, DVector<f64>, f64, f64)> = Vec::new(); // (transport, u, sqrt(lambda), z)
    for s in 0..n.saturating_sub(1) {
        let f = mat(&m.f[s * d * d..(s + 1) * d * d], d, d);
        let q = mat(&m.q[s * d * d..(s + 1) * d * d], d, d);
        let w = &x[s + 1] - &f * &x[s] - DVector::from_column_slice(&m.b[s * d..(s + 1) * d]);
        for (u, sq) in kink_directions(&q) {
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
        local_correction: 0.0,
    };
    (rec, jac)
}

/// L with L L^T = Q over Q's kink directions (D x n).
fn kink_factor(q: &DMatrix<f64>) -> DMatrix<f64> {
    let dirs = kink_directions(q);
    let mut l = DMatrix::<f64>::zeros(q.nrows(), dirs.len());
    for (c, (u, sq)) in dirs.iter().enumerate() {
        l.column_mut(c).copy_from(&(u * *sq));
    }
    l
}

/// The record of one accepted vertex (`vertex_record` in mille.py): per track its
/// material kinks between the vertex and its reference site, then its own rows; then
/// the beam spot (`bs`: centre and W with W^T W = cov^-1). None on a singular block.
pub fn vertex_record(vm: &VertexModel, bs: Option<([f64; 2], [[f64; 2]; 2])>) -> Option<Record> {
    let d = vm.d;
    let k = d - 2;
    let nv = vm.vertex_tracks.len();
    let theta = &vm.theta;
    struct Part {
        rec: Record,
        x: DMatrix<f64>,
        ls: Vec<DMatrix<f64>>,
        tz: DMatrix<f64>,
        c0: usize,
        nmat: usize,
        nloc: usize,
    }
    let mut parts = Vec::with_capacity(nv);
    let mut ncol = 3;
    let mut tcol: Vec<usize> = vec![0, 1, 2];
    let mut kink_at = 0;
    for (i, &t) in vm.vertex_tracks.iter().enumerate() {
        let m = vm.tracks[t as usize].1.as_ref()?;
        let (rec, jac) = track_linear(m);
        let nloc = rec.local.ncols();
        let jr = &jac[vm.ref_site[i] as usize];
        let tx = jr.columns(0, d).into_owned().try_inverse()?;
        let tz = -(&tx * jr.columns(d, nloc - d));
        let ftot = mat(&vm.f_tot[i * d * d..(i + 1) * d * d], d, d).try_inverse()?;
        let x = rec.local.columns(0, d) * &tx * ftot;
        let mut ls = Vec::new();
        while kink_at < vm.kink_track.len() && vm.kink_track[kink_at] == i as i64 {
            let g = mat(&vm.kink_g[kink_at * d * d..(kink_at + 1) * d * d], d, d);
            let q = mat(&vm.kink_q[kink_at * d * d..(kink_at + 1) * d * d], d, d);
            ls.push(g * kink_factor(&q));
            kink_at += 1;
        }
        let nmat = ls.iter().map(|l| l.ncols()).sum();
        tcol.extend(ncol..ncol + k);
        parts.push(Part { rec, x, ls, tz, c0: ncol, nmat, nloc });
        ncol += k + nmat + nloc - d;
    }
    let bs_rows = if bs.is_some() { 2 } else { 0 };
    let m: usize = parts.iter().map(|p| p.rec.residual.len() + p.nmat).sum::<usize>() + bs_rows;
    let mut loc = DMatrix::<f64>::zeros(m, ncol);
    let mut res = vec![0.0; m];
    let mut sig = vec![1.0; m];
    let mut glab = vec![[0i64; NDOF]; m];
    let mut gder = vec![[0.0; NDOF]; m];
    let mut row_start = Vec::with_capacity(nv + 1);
    let mut row = 0;
    for (i, p) in parts.iter().enumerate() {
        row_start.push(row);
        let mut cm = p.c0 + k;
        for l in &p.ls {
            for _ in 0..l.ncols() {
                loc[(row, cm)] = 1.0;
                row += 1;
                cm += 1;
            }
        }
        let nm = p.rec.residual.len();
        let jv = mat(&vm.dp_dv[i * d * 3..(i + 1) * d * 3], d, 3);
        let jq = mat(&vm.dp_dq[i * d * k..(i + 1) * d * k], d, k);
        loc.view_mut((row, 0), (nm, 3)).copy_from(&(&p.x * jv));
        loc.view_mut((row, p.c0), (nm, k)).copy_from(&(&p.x * jq));
        let mut cm = p.c0 + k;
        for l in &p.ls {
            loc.view_mut((row, cm), (nm, l.ncols())).copy_from(&(-(&p.x * l)));
            cm += l.ncols();
        }
        let own = p.rec.local.columns(d, p.nloc - d) + p.rec.local.columns(0, d) * &p.tz;
        loc.view_mut((row, cm), (nm, p.nloc - d)).copy_from(&own);
        let dp: DVector<f64> = DVector::from_fn(d, |c, _| vm.p_new[i * d + c] - vm.ref_p[i * d + c]);
        let xdp = &p.x * dp;
        for a in 0..nm {
            res[row + a] = p.rec.residual[a] - xdp[a];
            sig[row + a] = p.rec.sigma[a];
            glab[row + a] = p.rec.glab[a];
            gder[row + a] = p.rec.gder[a];
        }
        row += nm;
    }
    row_start.push(row);
    if let Some((c, w)) = bs {
        for a in 0..2 {
            loc[(row + a, 0)] = w[a][0];
            loc[(row + a, 1)] = w[a][1];
            res[row + a] = w[a][0] * (c[0] - theta[0]) + w[a][1] * (c[1] - theta[1]);
        }
    }
    // which columns are a track's own (-1: shared by all rows)
    let mut owner = vec![-1i64; ncol];
    for (i, p) in parts.iter().enumerate() {
        let first = if vm.mass.is_some() { p.c0 + k } else { p.c0 };
        for o in owner.iter_mut().take(p.c0 + k + p.nmat + p.nloc - d).skip(first) {
            *o = i as i64;
        }
    }
    let mut keep: Vec<usize> = (0..ncol).collect();
    if let Some((_, g)) = &vm.mass {
        // the exact mass constraint linearised where it holds, g . dtheta = 0: the theta
        // component best determined by it is eliminated from the local parameters
        let nt = g.len();
        let score = |j: usize| g[j].abs() * vm.theta_cov[j * nt + j].abs().sqrt();
        let j = (0..nt).fold(0, |b, c| if score(c) > score(b) { c } else { b });
        for (l, &tc) in tcol.iter().enumerate() {
            if l != j {
                let f = g[l] / g[j];
                for r in 0..m {
                    loc[(r, tc)] -= loc[(r, tcol[j])] * f;
                }
            }
        }
        keep.retain(|&c| c != tcol[j]);
    }
    let u = local_minimum(&loc, &res, &sig, &keep, &owner, &row_start)?;
    let mut corr = 0.0f64;
    for v in u.iter() {
        corr = corr.max(v.abs());
    }
    let local = DMatrix::from_fn(m, keep.len(), |r, c| loc[(r, keep[c])]);
    let fit = &local * &u;
    for r in 0..m {
        res[r] -= fit[r];
    }
    let chi2 = res.iter().zip(&sig).map(|(r, s)| (r / s) * (r / s)).sum();
    Some(Record { residual: res, sigma: sig, local, glab, gder, chi2, local_correction: corr })
}

/// The minimum u of sum_r ((res_r - loc_r . u) / sig_r)^2 over the columns `keep`:
/// each track's own columns (`owner`) appear only in its rows (`row_start`), so they
/// are eliminated per track and the shared columns solved by their Schur complement.
fn local_minimum(loc: &DMatrix<f64>, res: &[f64], sig: &[f64], keep: &[usize], owner: &[i64], row_start: &[usize]) -> Option<DVector<f64>> {
    let shared: Vec<usize> = (0..keep.len()).filter(|&c| owner[keep[c]] < 0).collect();
    let nb = shared.len();
    let m = loc.nrows();
    let w: Vec<f64> = sig.iter().map(|s| 1.0 / (s * s)).collect();
    let mut s = DMatrix::<f64>::zeros(nb, nb);
    let mut rb = DVector::<f64>::zeros(nb);
    // rows outside the tracks (the beam spot) touch shared columns only
    let tracks = row_start.len() - 1;
    let mut blocks = Vec::with_capacity(tracks);
    let add_shared = |s: &mut DMatrix<f64>, rb: &mut DVector<f64>, r: usize| {
        for (a, &ca) in shared.iter().enumerate() {
            let va = loc[(r, keep[ca])] * w[r];
            if va == 0.0 {
                continue;
            }
            rb[a] += va * res[r];
            for (b, &cb) in shared.iter().enumerate() {
                s[(a, b)] += va * loc[(r, keep[cb])];
            }
        }
    };
    for t in 0..tracks {
        let own: Vec<usize> = (0..keep.len()).filter(|&c| owner[keep[c]] == t as i64).collect();
        let (r0, r1) = (row_start[t], row_start[t + 1]);
        let lo = DMatrix::from_fn(r1 - r0, own.len(), |r, c| loc[(r0 + r, keep[own[c]])]);
        let lb = DMatrix::from_fn(r1 - r0, nb, |r, c| loc[(r0 + r, keep[shared[c]])]);
        let wr = DVector::from_fn(r1 - r0, |r, _| w[r0 + r]);
        let rr = DVector::from_fn(r1 - r0, |r, _| res[r0 + r] * w[r0 + r]);
        let low = DMatrix::from_fn(r1 - r0, own.len(), |r, c| lo[(r, c)] * wr[r]);
        let a = low.transpose() * &lo;
        let c = low.transpose() * &lb;
        let ro = lo.transpose() * &rr;
        let lbw = DMatrix::from_fn(r1 - r0, nb, |r, c| lb[(r, c)] * wr[r]);
        s += lbw.transpose() * &lb;
        rb += lb.transpose() * &rr;
        let ch = a.cholesky()?;
        let ainv_c = ch.solve(&c);
        let ainv_r = ch.solve(&ro);
        s -= c.transpose() * &ainv_c;
        rb -= c.transpose() * &ainv_r;
        blocks.push((own, ainv_c, ainv_r));
    }
    for r in row_start[tracks]..m {
        add_shared(&mut s, &mut rb, r);
    }
    let ub = if nb > 0 { s.lu().solve(&rb)? } else { DVector::zeros(0) };
    let mut u = DVector::<f64>::zeros(keep.len());
    for (a, &c) in shared.iter().enumerate() {
        u[c] = ub[a];
    }
    for (own, ainv_c, ainv_r) in blocks {
        let uo = ainv_r - ainv_c * &ub;
        for (a, &c) in own.iter().enumerate() {
            u[c] = uo[a];
        }
    }
    Some(u)
}
