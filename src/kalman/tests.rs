//! The paths against a dense least-squares truth and against each other.

use super::*;
use super::general::hch;
use nalgebra::{DMatrix, DVector, SMatrix, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

type R = rand::rngs::StdRng;

fn rnd<const A: usize, const B: usize>(rng: &mut R, s: f64) -> SMatrix<f64, A, B> {
    SMatrix::<f64, A, B>::from_fn(|_, _| s * rng.sample::<f64, _>(StandardNormal))
}

fn spd<const D: usize>(rng: &mut R, scale: f64, rank: usize) -> Matd<D> {
    let mut m = Matd::<D>::zeros();
    for _ in 0..rank {
        let v: Vecd<D> = rnd(rng, 1.0);
        m += v * v.transpose();
    }
    m * scale
}

/// A random model: F = near-identity with drift, random rows, some sites unmeasured.
fn model<const D: usize>(rng: &mut R, n: usize, qrank: usize) -> Chain<D> {
    let mut ch = Chain::<D>::default();
    for s in 0..n {
        let a = ch.rows.len() as u32;
        let k = if s % 5 == 3 { 0 } else { 1 + (s % 2) };
        for _ in 0..k {
            ch.rows.push(Row::new(rnd(rng, 1.0), 0.1 + rng.random::<f64>(), rng.sample(StandardNormal)));
        }
        ch.site_rows.push((a, ch.rows.len() as u32));
        if s + 1 < n {
            // straight-line-like transport (drift in the upper off-diagonal) plus a perturbation
            let mut f = Matd::<D>::identity() + rnd::<D, D>(rng, 0.05);
            for i in 0..D / 2 {
                f[(i, i + D / 2)] += 0.5;
            }
            ch.f.push(f);
            ch.b.push(rnd(rng, 0.3));
            ch.q.push(spd(rng, 0.05, qrank));
        }
    }
    ch.x0 = rnd(rng, 1.0);
    ch.c0 = spd::<D>(rng, 1.0, D) + Matd::<D>::identity();
    ch
}

/// Dense least squares over (x0, whitened process-noise terms): posterior of all states.
fn dense<const D: usize>(ch: &Chain<D>) -> (DVector<f64>, DMatrix<f64>, f64) {
    let n = ch.n_sites();
    // noise parametrisation w_s = L_s z_s, L_s from the non-zero eigenvalues of Q_s
    let mut ls: Vec<DMatrix<f64>> = Vec::new();
    for s in 0..n.saturating_sub(1) {
        let q = ch.transport(s).1;
        let e = SymmetricEigen::new(DMatrix::from_column_slice(D, D, q.as_slice()));
        let cols: Vec<usize> = (0..D).filter(|&i| e.eigenvalues[i] > 1e-12 * e.eigenvalues.amax()).collect();
        let mut l = DMatrix::zeros(D, cols.len());
        for (c, &i) in cols.iter().enumerate() {
            l.set_column(c, &(e.eigenvectors.column(i) * e.eigenvalues[i].sqrt()));
        }
        ls.push(l);
    }
    let np = D + ls.iter().map(|l| l.ncols()).sum::<usize>();
    // x_s = T_s p + c_s (affine in the parameters)
    let mut t = vec![DMatrix::<f64>::zeros(D, np); n];
    let mut c = vec![DVector::<f64>::zeros(D); n];
    for i in 0..D {
        t[0][(i, i)] = 1.0;
    }
    let mut off = D;
    for s in 0..n - 1 {
        let f = DMatrix::from_column_slice(D, D, ch.transport(s).0.as_slice());
        let mut tn = &f * &t[s];
        let l = &ls[s];
        tn.view_mut((0, off), (D, l.ncols())).copy_from(l);
        off += l.ncols();
        c[s + 1] = &f * &c[s] + DVector::from_column_slice(ch.b[s].as_slice());
        t[s + 1] = tn;
    }
    // Whitened design matrix: prior rows C0^{-1/2}, unit rows for z, measurement rows / sqrt(v).
    // Solved by QR (better conditioned than the normal equations).
    let nrow = D + (np - D) + ch.rows.len();
    let mut a = DMatrix::<f64>::zeros(nrow, np);
    let mut y = DVector::<f64>::zeros(nrow);
    let c0 = DMatrix::from_column_slice(D, D, ch.c0.as_slice());
    let l0 = c0.clone().cholesky().unwrap().l();
    let l0i = l0.try_inverse().unwrap();
    let x0 = DVector::from_column_slice(ch.x0.as_slice());
    a.view_mut((0, 0), (D, D)).copy_from(&l0i);
    y.rows_mut(0, D).copy_from(&(&l0i * &x0));
    for i in D..np {
        a[(i, i)] = 1.0;
    }
    let mut k = np;
    for s in 0..n {
        for row in ch.rows_of(s) {
            let h = DVector::from_column_slice(row.h.as_slice());
            let hp = t[s].transpose() * &h; // d m / d p
            let w = 1.0 / row.v.sqrt();
            a.row_mut(k).copy_from(&(hp.transpose() * w));
            y[k] = (row.m - h.dot(&c[s])) * w;
            k += 1;
        }
    }
    let qr = a.clone().qr();
    let rr = qr.r();
    let qty = qr.q().transpose() * &y;
    let p = rr.solve_upper_triangular(&qty).unwrap();
    let rinv = rr.solve_upper_triangular(&DMatrix::identity(np, np)).unwrap();
    let cov = &rinv * rinv.transpose();
    let chi2 = (&a * &p - &y).norm_squared();
    let mut xs = DVector::<f64>::zeros(n * D);
    let mut big_t = DMatrix::<f64>::zeros(n * D, np);
    for s in 0..n {
        let xsv = &t[s] * &p + &c[s];
        xs.rows_mut(s * D, D).copy_from(&xsv);
        big_t.view_mut((s * D, 0), (D, np)).copy_from(&t[s]);
    }
    let gc = &big_t * cov * big_t.transpose();
    (xs, gc, chi2)
}

/// Straight-line transports with kink noise at their start (the fit's chain in a
/// field-free detector): `straight_dz` set, so `smooth` takes its sparse path.
/// Every third transport has no material (Q = 0), every third row is a unit row.
fn model_straight<const D: usize>(rng: &mut R, n: usize) -> Chain<D> {
    let mut ch = model::<D>(rng, n, 0);
    // every third row measures a state component directly (the unit-row path)
    for (k, row) in ch.rows.iter_mut().enumerate() {
        if k % 3 == 0 {
            let mut h = Vecd::<D>::zeros();
            h[k % 2] = 1.0;
            *row = Row::new(h, row.v, row.m);
            assert_eq!(row.unit, (k % 2) as i32);
        }
    }
    ch.f.clear();
    ch.q.clear();
    for s in 0..n.saturating_sub(1) {
        let dz = 5.0 + 20.0 * rng.random::<f64>();
        let mut f = Matd::<D>::identity();
        f[(0, 2)] = dz;
        f[(1, 3)] = dz;
        let mut g = SMatrix::<f64, D, 2>::zeros();
        g[(2, 0)] = 1.0;
        g[(3, 1)] = 1.0;
        let qt = if s % 3 == 2 { SMatrix::<f64, 2, 2>::zeros() } else { spd::<2>(rng, 0.01, 2) };
        let fg = f * g;
        ch.q.push(fg * qt * fg.transpose());
        ch.f.push(f);
        ch.b[s] = Vecd::<D>::zeros();
        ch.straight_dz.push(dz);
        ch.qt.push([qt[(0, 0)], qt[(0, 1)], qt[(1, 1)]]);
    }
    ch
}

fn check<const D: usize>(seed: u64, n: usize, qrank: usize) {
    let mut rng = R::seed_from_u64(seed);
    let ch = model::<D>(&mut rng, n, qrank);
    check_chain(&ch, qrank);
}

fn check_chain<const D: usize>(ch: &Chain<D>, qrank: usize) {
    let n = ch.n_sites();
    let ch = ch.clone();
    let mut sm = Smoothed::<D>::default();
    smooth(&ch, &mut sm).unwrap();
    let (xs, gc, chi2) = dense(&ch);
    let tol = 1e-9;
    let gmax = gc.amax();
    for i in 0..n {
        for k in 0..D {
            assert!((sm.x[i][k] - xs[i * D + k]).abs() <= tol * xs.amax(), "D={D} n={n} q={qrank} state {i} {k}: {} vs {} (max {})", sm.x[i][k], xs[i * D + k], xs.amax());
        }
        for j in 0..n {
            let cij = sm.cross_covariance(i, j);
            for r in 0..D {
                for c in 0..D {
                    let d = (cij[(r, c)] - gc[(i * D + r, j * D + c)]).abs();
                    assert!(d <= tol * gmax, "D={D} n={n} q={qrank} C[{i},{j}]({r},{c}): {} vs {}", cij[(r, c)], gc[(i * D + r, j * D + c)]);
                }
            }
        }
    }
    assert!((sm.chi2 - chi2).abs() <= tol * chi2.abs().max(1.0), "chi2 {} vs {chi2}", sm.chi2);
    // H C H^T from the row recursion against the dense global covariance
    let mut hchv = Vec::new();
    let mut buf = Vec::new();
    hch(&ch, &sm, &mut hchv, &mut buf);
    let nr = ch.rows.len();
    let mut site_of = Vec::new();
    for s in 0..n {
        for _ in ch.rows_of(s) {
            site_of.push(s);
        }
    }
    let mut hmax: f64 = 0.0;
    let mut dense_hch = vec![0.0; nr * nr];
    for a in 0..nr {
        for b in 0..nr {
            let (si, sj) = (site_of[a], site_of[b]);
            let blk = gc.view((si * D, sj * D), (D, D));
            let ha = DVector::from_column_slice(ch.rows[a].h.as_slice());
            let hb = DVector::from_column_slice(ch.rows[b].h.as_slice());
            dense_hch[a * nr + b] = ha.dot(&(blk * hb));
            hmax = hmax.max(dense_hch[a * nr + b].abs());
        }
    }
    for k in 0..nr * nr {
        assert!((hchv[k] - dense_hch[k]).abs() <= tol * hmax, "HCH {k}");
    }
}

#[test]
fn smoother_equals_dense_least_squares() {
    for (seed, n) in [(1u64, 2usize), (2, 3), (3, 7), (4, 20), (5, 50)] {
        check::<2>(seed, n, 2);
        check::<2>(seed + 100, n, 1);
        check::<4>(seed, n, 4);
        check::<4>(seed + 200, n, 2);
        check::<4>(seed + 300, n, 0);
        check::<5>(seed, n, 5);
        check::<5>(seed + 400, n, 2);
    }
}

/// The sparse straight-line path (gains from the rank-2 form) against the dense
/// least-squares truth, and against the general path on the same model.
#[test]
fn straight_path_equals_dense_and_general() {
    for (seed, n) in [(11u64, 2usize), (12, 3), (13, 8), (14, 25)] {
        let mut rng = R::seed_from_u64(seed);
        let ch4 = model_straight::<4>(&mut rng, n);
        check_chain(&ch4, 2);
        let ch5 = model_straight::<5>(&mut rng, n);
        check_chain(&ch5, 2);
        let mut general = ch4.clone();
        general.straight_dz.clear();
        let (mut a, mut b) = (Smoothed::<4>::default(), Smoothed::<4>::default());
        smooth(&ch4, &mut a).unwrap();
        smooth(&general, &mut b).unwrap();
        let cmax = b.c.iter().map(|c| c.amax()).fold(0.0, f64::max);
        for s in 0..n {
            assert!((a.x[s] - b.x[s]).amax() < 1e-10 * b.x[s].amax().max(1.0), "x {s}");
            assert!((a.c[s] - b.c[s]).amax() < 1e-10 * cmax, "C {s}");
            if s + 1 < n {
                assert!((a.a[s] - b.a[s]).amax() < 1e-9, "A {s}: {} vs {}", a.a[s], b.a[s]);
            }
        }
        assert!((a.chi2 - b.chi2).abs() < 1e-10 * b.chi2.max(1.0));
    }
}

/// A chain that falls apart into projections (`split_basis`): Highland-like kinks
/// Q_t = th^2 (I + t t^T) with one slope t, pixels with random orientations and
/// equal variances, single rows along the kink axes, unmeasured sites, an affine
/// part, an isotropic prior.
fn model_split(rng: &mut R, n: usize, t: (f64, f64)) -> Chain<4> {
    let mut ch = model_straight::<4>(rng, n);
    let tn = (t.0 * t.0 + t.1 * t.1).sqrt();
    let (c, s) = if tn > 0.0 { (t.0 / tn, t.1 / tn) } else { (1.0, 0.0) };
    let mut rows = Vec::new();
    for k in 0..n {
        let a = rows.len() as u32;
        let v = 0.1 + rng.random::<f64>();
        match k % 4 {
            0 | 2 => {
                let phi: f64 = rng.random::<f64>() * 6.0;
                let (sp, cp) = phi.sin_cos();
                let sgn = if k % 8 == 2 { -1.0 } else { 1.0 }; // a reflection too
                rows.push(Row::new(Vecd::<4>::new(cp, sp, 0.0, 0.0), v, rng.sample(StandardNormal)));
                rows.push(Row::new(Vecd::<4>::new(-sp * sgn, cp * sgn, 0.0, 0.0), v, rng.sample(StandardNormal)));
            }
            1 => {
                // one row along the slope or across it
                let h = if k % 8 == 1 { Vecd::<4>::new(c, s, 0.0, 0.0) * 0.7 } else { Vecd::<4>::new(-s, c, 0.0, 0.0) * -1.3 };
                rows.push(Row::new(h, v, rng.sample(StandardNormal)));
            }
            _ => {}
        }
        ch.site_rows[k] = (a, rows.len() as u32);
    }
    ch.rows = rows;
    for k in 0..n.saturating_sub(1) {
        let th2 = if k % 3 == 2 { 0.0 } else { 1e-3 * (0.5 + rng.random::<f64>()) };
        ch.qt[k] = [th2 * (1.0 + t.0 * t.0), th2 * t.0 * t.1, th2 * (1.0 + t.1 * t.1)];
        ch.b[k] = rnd(rng, 0.3);
    }
    // F and Q left out: `transport` builds them
    ch.f.clear();
    ch.q.clear();
    ch.c0 = Matd::<4>::from_diagonal(&Vecd::<4>::new(2.0, 2.0, 0.5, 0.5));
    ch.c0[(0, 2)] = 0.3;
    ch.c0[(2, 0)] = 0.3;
    ch.c0[(1, 3)] = 0.3;
    ch.c0[(3, 1)] = 0.3;
    ch
}

/// The split path against the dense least-squares truth and the D = 4 straight
/// path; chains that do not fall apart are recognised.
#[test]
fn split_path_equals_dense_and_straight() {
    for (seed, n, t) in [(21u64, 2usize, (0.3, -0.2)), (22, 3, (0.0, 0.0)), (23, 9, (0.05, 0.4)), (24, 26, (-0.7, 0.01)), (25, 12, (0.0, 0.2))] {
        let mut rng = R::seed_from_u64(seed);
        let mut ch = model_split(&mut rng, n, t);
        ch.class = TrackClass::Split(split_basis(&ch).unwrap_or_else(|| panic!("seed {seed}: not recognised as split")));
        check_chain(&ch, 2);
        let (mut a, mut b) = (Smoothed::<4>::default(), Smoothed::<4>::default());
        Split.smooth(&ch, &mut a).unwrap();
        assert!(matches!(a.path(), TrackClass::Split(_)));
        Straight.smooth(&ch, &mut b).unwrap();
        let cmax = b.c.iter().map(|c| c.amax()).fold(0.0, f64::max);
        for s in 0..n {
            assert!((a.x[s] - b.x[s]).amax() < 1e-10 * b.x[s].amax().max(1.0), "x {s}");
            assert!((a.c[s] - b.c[s]).amax() < 1e-10 * cmax, "C {s}");
            if s + 1 < n {
                assert!((a.a[s] - b.a[s]).amax() < 1e-9, "A {s}: {} vs {}", a.a[s], b.a[s]);
            }
        }
        assert!((a.chi2 - b.chi2).abs() < 1e-10 * b.chi2.max(1.0));
        // H C H^T from the projections against the D = 4 recursion
        let (mut ha, mut hb, mut buf) = (Vec::new(), Vec::new(), Vec::new());
        Split.hch(&ch, &a, &mut ha, &mut buf);
        hch(&ch, &b, &mut hb, &mut buf);
        let hmax = hb.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(hmax > 0.0);
        for (k, (x, y)) in ha.iter().zip(&hb).enumerate() {
            assert!((x - y).abs() < 1e-10 * hmax, "seed {seed}: HCH[{k}] {x} vs {y}");
        }
        // what breaks the split: unequal pixel variances, a row across the axes, a kink
        // with other axes, an anisotropic prior
        let mut bad = ch.clone();
        bad.rows[1].v *= 1.5;
        assert!(split_basis(&bad).is_none());
        let mut bad = ch.clone();
        let r = bad.rows[0];
        bad.rows[0] = Row::new(Vecd::<4>::new(0.6, 0.8, 0.0, 0.0), r.v, r.m);
        bad.rows[1] = Row::new(Vecd::<4>::new(0.6, 0.8, 0.0, 0.0), r.v, r.m);
        assert!(split_basis(&bad).is_none());
        if n > 2 {
            let mut bad = ch.clone();
            bad.qt[1][1] += 0.3 * bad.qt[1][0];
            assert!(split_basis(&bad).is_none());
        }
        let mut bad = ch.clone();
        bad.c0[(1, 1)] *= 1.1;
        assert!(split_basis(&bad).is_none());
    }
}

/// A chain whose transports have the form of a field's (`Chain::f_block`: identity
/// position columns, q/p carried, a random 4 x 3 block): the block products give the
/// dense products' smoothing to rounding.
#[test]
fn field_block_transports_smooth_as_dense_ones() {
    let mut rng = R::seed_from_u64(17);
    let mut ch = model::<5>(&mut rng, 9, 2);
    for f in ch.f.iter_mut() {
        let mut g = Matd::<5>::identity();
        for r in 0..4 {
            for c in 2..5 {
                g[(r, c)] += f[(r, c)] - if r == c { 1.0 } else { 0.0 };
            }
        }
        g[(0, 2)] += 20.0;
        g[(1, 3)] += 20.0;
        *f = g;
    }
    for q in ch.q.iter_mut() {
        // noise on the slopes only, carried into the positions
        let mut m = Matd::<5>::zeros();
        for r in 0..5 {
            for c in 0..5 {
                if r < 4 && c < 4 {
                    m[(r, c)] = q[(r, c)];
                }
            }
        }
        *q = m;
    }
    let mut dense = Smoothed::<5>::default();
    smooth(&ch, &mut dense).unwrap();
    ch.f_block = true;
    let mut block = Smoothed::<5>::default();
    smooth(&ch, &mut block).unwrap();
    assert!((dense.chi2 - block.chi2).abs() < 1e-12 * dense.chi2.abs().max(1.0));
    for s in 0..ch.n_sites() {
        let scale = dense.c[s].amax().max(1.0);
        assert!((dense.x[s] - block.x[s]).amax() < 1e-10 * dense.x[s].amax().max(1.0), "x at {s}");
        assert!((dense.c[s] - block.c[s]).amax() < 1e-10 * scale, "C at {s}");
    }
}
