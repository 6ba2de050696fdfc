//! Kalman filter, RTS smoother and the global covariance matrix of the
//! smoothed states (Hulsbergen, NIM A 600 (2009) 471, theory.md sections 2-3).
//!
//! The model is affine: x_{s+1} = F_s x_s + b_s + w_s, cov(w_s) = Q_s (may be
//! singular), and each site carries zero or more scalar measurement rows
//! m = h . x + e, var(e) = v (a correlated k-dim measurement is whitened into
//! rows by the caller). The prior x0, C0 acts on site 0.

use nalgebra::{SMatrix, SVector};

pub type Vecd<const D: usize> = SVector<f64, D>;
pub type Matd<const D: usize> = SMatrix<f64, D, D>;

#[derive(Clone, Copy, Debug)]
pub struct Row<const D: usize> {
    pub h: Vecd<D>,
    pub v: f64,
    pub m: f64,
    /// k if h is the unit vector e_k (a pixel or strip coordinate measured directly),
    /// else -1: lets the updates take a column of C instead of C h
    pub unit: i32,
}

impl<const D: usize> Row<D> {
    pub fn new(h: Vecd<D>, v: f64, m: f64) -> Row<D> {
        let (mut unit, mut nnz) = (-1, 0);
        for k in 0..D {
            if h[k] != 0.0 {
                nnz += 1;
                if h[k] == 1.0 {
                    unit = k as i32;
                }
            }
        }
        Row { h, v, m, unit: if nnz == 1 { unit } else { -1 } }
    }
    /// C h
    #[inline(always)]
    pub fn c_h(&self, c: &Matd<D>) -> Vecd<D> {
        if self.unit >= 0 {
            c.column(self.unit as usize).into_owned()
        } else {
            c * self.h
        }
    }
    /// h . x
    #[inline(always)]
    pub fn dot(&self, x: &Vecd<D>) -> f64 {
        if self.unit >= 0 {
            x[self.unit as usize]
        } else {
            self.h.dot(x)
        }
    }
}

/// The linear(ised) model of one track.
#[derive(Clone, Debug)]
pub struct Chain<const D: usize> {
    /// per site: range into `rows`
    pub site_rows: Vec<(u32, u32)>,
    pub rows: Vec<Row<D>>,
    /// transports s -> s+1 (n - 1 of each): x_{s+1} = F x_s + b + w, cov(w) = Q.
    /// A chain of straight-line transports (`straight_dz`) may leave F and Q out (f and
    /// q empty): `transport` builds them from dz and Q_t.
    pub f: Vec<Matd<D>>,
    pub b: Vec<Vecd<D>>,
    pub q: Vec<Matd<D>>,
    /// per transport: dz if F is the straight-line transport (x += tx dz, y += ty dz)
    /// AND Q is a kink at its start, Q = F G Q_t G^T F^T with G the slope columns;
    /// NaN for a general F or Q. Lets the filter and the smoother use the sparse
    /// forms (see `smooth`).
    pub straight_dz: Vec<f64>,
    /// per straight transport: the kink covariance Q_t as (xx, xy, yy)
    pub qt: Vec<[f64; 3]>,
    /// Some((c, s)): the builder's word that the chain falls apart into independent
    /// projections along e0 = (c, s) and e1 = (-s, c) (see `split_basis`), which
    /// `smooth` then fits separately
    pub split: Option<(f64, f64)>,
    pub x0: Vecd<D>,
    pub c0: Matd<D>,
}

impl<const D: usize> Default for Chain<D> {
    fn default() -> Self {
        Chain {
            site_rows: Vec::new(),
            rows: Vec::new(),
            f: Vec::new(),
            b: Vec::new(),
            q: Vec::new(),
            straight_dz: Vec::new(),
            qt: Vec::new(),
            split: None,
            x0: Vecd::<D>::zeros(),
            c0: Matd::<D>::identity(),
        }
    }
}

impl<const D: usize> Chain<D> {
    pub fn clear(&mut self) {
        self.site_rows.clear();
        self.rows.clear();
        self.f.clear();
        self.b.clear();
        self.q.clear();
        self.straight_dz.clear();
        self.qt.clear();
        self.split = None;
    }

    /// F_s M (M square), using the straight-line form where known.
    #[inline]
    fn f_times(&self, s: usize, m: &Matd<D>) -> Matd<D> {
        let dz = self.straight_dz.get(s).copied().unwrap_or(f64::NAN);
        if dz.is_nan() {
            return self.f[s] * m;
        }
        let mut o = *m;
        for c in 0..D {
            o[(0, c)] += dz * m[(2, c)];
            o[(1, c)] += dz * m[(3, c)];
        }
        o
    }

    /// F_s C F_s^T for symmetric C.
    #[inline]
    fn f_c_ft(&self, s: usize, c: &Matd<D>) -> Matd<D> {
        let dz = self.straight_dz.get(s).copied().unwrap_or(f64::NAN);
        if dz.is_nan() {
            return self.f[s] * c * self.f[s].transpose();
        }
        let mut o = self.f_times(s, c);
        for r in 0..D {
            o[(r, 0)] += dz * o[(r, 2)];
            o[(r, 1)] += dz * o[(r, 3)];
        }
        o
    }
    pub fn n_sites(&self) -> usize {
        self.site_rows.len()
    }
    /// Whether every transport is a straight line with its kink (dz and Q_t given).
    pub fn is_straight(&self) -> bool {
        let m = self.n_sites().saturating_sub(1);
        D >= 4 && self.straight_dz.len() == m && self.qt.len() == m && self.straight_dz.iter().all(|d| d.is_finite())
    }
    /// F_s and Q_s of transport s (built from dz and Q_t where the chain leaves them out).
    pub fn transport(&self, s: usize) -> (Matd<D>, Matd<D>) {
        if s < self.f.len() {
            return (self.f[s], self.q[s]);
        }
        let dz = self.straight_dz[s];
        let mut f = Matd::<D>::identity();
        f[(0, 2)] = dz;
        f[(1, 3)] = dz;
        (f, straight_q(dz, self.qt[s]))
    }
    pub fn rows_of(&self, s: usize) -> &[Row<D>] {
        let (a, b) = self.site_rows[s];
        &self.rows[a as usize..b as usize]
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum KalmanError {
    /// a predicted or filtered covariance lost positive definiteness at this site
    NotPositiveDefinite(usize),
    /// the model has no sites
    Empty,
}

/// Filter and smoother results; buffers are reused between tracks.
#[derive(Clone, Debug, Default)]
pub struct Smoothed<const D: usize> {
    // The filter's intermediate results (predicted and filtered) of the D-dimensional
    // paths; the split path (`smooth_split`) keeps its own, per projection, in `proj`.
    x_pred: Vec<Vecd<D>>,
    c_pred: Vec<Matd<D>>,
    x_filt: Vec<Vecd<D>>,
    c_filt: Vec<Matd<D>>,
    proj: Vec<ProjSite>,
    /// the axes if the last `smooth` took the split path
    split: Option<(f64, f64)>,
    /// whether `remove_prior_split` ran on these results, and then C'_00 (the state
    /// covariance at site 0 without the prior) per projection: (pp, pt, tt)
    prior_removed: bool,
    c00: [[f64; 2]; 3],
    pub x: Vec<Vecd<D>>,
    pub c: Vec<Matd<D>>,
    /// smoother gains A_s = C_s F_s^T (C_{s+1}^s)^-1
    pub a: Vec<Matd<D>>,
    pub chi2: f64,
    pub n_rows: usize,
}

/// Q = (F G) Q_t (F G)^T of a straight-line transport over dz (F G = (dz I, I)):
/// blocks dz^2 Q_t, dz Q_t, Q_t.
#[inline(always)]
pub fn straight_q<const D: usize>(dz: f64, qt: [f64; 3]) -> Matd<D> {
    let mut q = Matd::<D>::zeros();
    let qt = [[qt[0], qt[1]], [qt[1], qt[2]]];
    for a in 0..2 {
        for b in 0..2 {
            q[(a, b)] = dz * dz * qt[a][b];
            q[(a, 2 + b)] = dz * qt[a][b];
            q[(2 + a, b)] = dz * qt[a][b];
            q[(2 + a, 2 + b)] = qt[a][b];
        }
    }
    q
}

fn symmetrise<const D: usize>(m: &mut Matd<D>) {
    for i in 0..D {
        for j in 0..i {
            let a = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = a;
            m[(j, i)] = a;
        }
    }
}

/// Run the filter and the RTS smoother.
pub fn smooth<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
    smooth_paths(ch, out, true)
}

/// `smooth`; `split`: whether the decoupled projections (`smooth_split`) may be used
/// (false in tests that compare the paths).
fn smooth_paths<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, split: bool) -> Result<(), KalmanError> {
    let n = ch.n_sites();
    if n == 0 {
        return Err(KalmanError::Empty);
    }
    let resize = |v: &mut Vec<Vecd<D>>| v.resize(n, Vecd::<D>::zeros());
    let resizem = |v: &mut Vec<Matd<D>>| v.resize(n, Matd::<D>::zeros());
    resize(&mut out.x_pred);
    resize(&mut out.x_filt);
    resize(&mut out.x);
    resizem(&mut out.c_pred);
    resizem(&mut out.c_filt);
    resizem(&mut out.c);
    out.a.resize(n.saturating_sub(1), Matd::<D>::zeros());
    out.chi2 = 0.0;
    out.n_rows = ch.rows.len();
    out.split = None;
    out.prior_removed = false;

    let straight = ch.is_straight();
    if let (true, true, Some(axes)) = (straight && D == 4, split, ch.split) {
        if split_prepare(ch, &mut out.proj, axes) {
            return smooth_split(ch, out, axes);
        }
    }
    if straight {
        return smooth_straight(ch, out);
    }
    // Filter.
    for s in 0..n {
        let (x, c) = if s == 0 {
            (ch.x0, ch.c0)
        } else {
            let xp = ch.f[s - 1] * out.x_filt[s - 1] + ch.b[s - 1];
            let mut cp = ch.f_c_ft(s - 1, &out.c_filt[s - 1]) + ch.q[s - 1];
            symmetrise(&mut cp);
            (xp, cp)
        };
        filter_site(ch, out, s, x, c)?;
    }

    // Smoother.
    out.x[n - 1] = out.x_filt[n - 1];
    out.c[n - 1] = out.c_filt[n - 1];
    for s in (0..n - 1).rev() {
        // A = C F^T P^-1  <=>  A^T = P^-1 F C
        let fc = ch.f_times(s, &out.c_filt[s]);
        let a = spd_solve(&out.c_pred[s + 1], &fc).ok_or(KalmanError::NotPositiveDefinite(s + 1))?.transpose();
        let x = out.x_filt[s] + a * (out.x[s + 1] - out.x_pred[s + 1]);
        let mut c = out.c_filt[s] + a * (out.c[s + 1] - out.c_pred[s + 1]) * a.transpose();
        symmetrise(&mut c);
        out.a[s] = a;
        out.x[s] = x;
        out.c[s] = c;
    }
    Ok(())
}

/// The filter at site s from its prediction (x, c): store the prediction, apply the
/// site's rows as sequential scalar updates (for uncorrelated rows identical to the
/// joint update), check and store the filtered state.
#[inline(always)]
fn filter_site<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, s: usize, mut x: Vecd<D>, mut c: Matd<D>) -> Result<(), KalmanError> {
    out.x_pred[s] = x;
    out.c_pred[s] = c;
    for row in ch.rows_of(s) {
        let (r, sres) = update_row(&mut x, &mut c, row).ok_or(KalmanError::NotPositiveDefinite(s))?;
        out.chi2 += r * r / sres;
    }
    for i in 0..D {
        if !(c[(i, i)] > 0.0) {
            return Err(KalmanError::NotPositiveDefinite(s));
        }
    }
    out.x_filt[s] = x;
    out.c_filt[s] = c;
    Ok(())
}

/// Upper triangle into the lower (for results that are symmetric up to rounding).
#[inline(always)]
fn mirror_upper<const D: usize>(m: &mut Matd<D>) {
    for i in 0..D {
        for j in 0..i {
            m[(i, j)] = m[(j, i)];
        }
    }
}

/// One scalar measurement update of (x, c): returns (r, S) or None if S <= 0.
/// Only the upper triangle of the covariance update is computed (it is symmetric).
#[inline(always)]
fn update_row<const D: usize>(x: &mut Vecd<D>, c: &mut Matd<D>, row: &Row<D>) -> Option<(f64, f64)> {
    let ch_ = row.c_h(c);
    let sres = row.v + row.dot(&ch_);
    if !(sres > 0.0) {
        return None;
    }
    let r = row.m - row.dot(x);
    let inv = 1.0 / sres;
    for i in 0..D {
        x[i] += ch_[i] * (r * inv);
        let ki = ch_[i] * inv;
        for j in i..D {
            c[(i, j)] -= ki * ch_[j];
        }
    }
    mirror_upper(c);
    Some((r, sres))
}

/// `smooth` for a chain of straight-line transports with kink noise (D >= 4, the
/// first four components x, y, tx, ty; see `Chain::straight_dz`). Same results as
/// the general path to rounding, in fewer operations:
/// - prediction F C F^T by row and column additions;
/// - smoother gain without the D x D solve: with P = F C F^T + F G Q_t G^T F^T,
///   C F^T = F^-1 (P - Q), so A = C F^T P^-1 = F^-1 - G Q_t (P^-1 F G)^T: one
///   Cholesky of P, two solves for the columns F G, a rank-2 correction of F^-1
///   (A = F^-1 exactly where Q = 0);
/// - the gains in a loop of their own (independent per site);
/// - covariance updates on the upper triangle.
fn smooth_straight<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
    let n = ch.n_sites();
    for s in 0..n {
        let (x, c) = if s == 0 {
            (ch.x0, ch.c0)
        } else {
            let dz = ch.straight_dz[s - 1];
            let xf = &out.x_filt[s - 1];
            let mut xp = *xf + ch.b[s - 1];
            xp[0] += dz * xf[2];
            xp[1] += dz * xf[3];
            // F C F^T + Q, upper triangle
            let cf = &out.c_filt[s - 1];
            let mut fc = *cf; // F C: rows 0, 1 gain dz x rows 2, 3
            for j in 0..D {
                fc[(0, j)] += dz * cf[(2, j)];
                fc[(1, j)] += dz * cf[(3, j)];
            }
            let q = straight_q::<D>(dz, ch.qt[s - 1]);
            let mut cp = Matd::<D>::zeros();
            for i in 0..D {
                for j in i..D {
                    // (F C F^T)_ij = (F C)_ij + dz (F C)_i,j+2 for j < 2
                    let mut v = fc[(i, j)];
                    if j < 2 {
                        v += dz * fc[(i, j + 2)];
                    }
                    cp[(i, j)] = v + q[(i, j)];
                }
            }
            mirror_upper(&mut cp);
            (xp, cp)
        };
        filter_site(ch, out, s, x, c)?;
    }
    // Gains (independent per site, so they overlap in the pipeline):
    // A_{s-1} = F^-1 - G Q_t X^T with P_s X = F G.
    for s in 1..n {
        let dz = ch.straight_dz[s - 1];
        let mut a = Matd::<D>::identity();
        a[(0, 2)] = -dz;
        a[(1, 3)] = -dz;
        let [qxx, qxy, qyy] = ch.qt[s - 1];
        if qxx != 0.0 || qyy != 0.0 || qxy != 0.0 {
            let mut fg = SMatrix::<f64, D, 2>::zeros();
            fg[(0, 0)] = dz;
            fg[(1, 1)] = dz;
            fg[(2, 0)] = 1.0;
            fg[(3, 1)] = 1.0;
            let xg = spd_solve(&out.c_pred[s], &fg).ok_or(KalmanError::NotPositiveDefinite(s))?;
            // rows 2, 3 of A: minus Q_t X^T
            for r in 0..2 {
                for col in 0..D {
                    let (q0, q1) = if r == 0 { (qxx, qxy) } else { (qxy, qyy) };
                    a[(2 + r, col)] -= q0 * xg[(col, 0)] + q1 * xg[(col, 1)];
                }
            }
        }
        out.a[s - 1] = a;
    }
    out.x[n - 1] = out.x_filt[n - 1];
    out.c[n - 1] = out.c_filt[n - 1];
    // Smoother. Rows 0, 1 of A are those of F^-1, (1, 0, -dz, 0) and (0, 1, 0, -dz):
    // products with them are one FMA per element.
    for s in (0..n - 1).rev() {
        let a = &out.a[s];
        let dz = ch.straight_dz[s];
        let dx = out.x[s + 1] - out.x_pred[s + 1];
        let mut x = out.x_filt[s];
        x[0] += dx[0] - dz * dx[2];
        x[1] += dx[1] - dz * dx[3];
        for i in 2..D {
            let mut v = 0.0;
            for k in 0..D {
                v += a[(i, k)] * dx[k];
            }
            x[i] += v;
        }
        out.x[s] = x;
        let delta = out.c[s + 1] - out.c_pred[s + 1];
        // t = A delta
        let mut t = delta;
        for j in 0..D {
            t[(0, j)] = delta[(0, j)] - dz * delta[(2, j)];
            t[(1, j)] = delta[(1, j)] - dz * delta[(3, j)];
            for i in 2..D {
                let mut v = 0.0;
                for k in 0..D {
                    v += a[(i, k)] * delta[(k, j)];
                }
                t[(i, j)] = v;
            }
        }
        // C = C_f + t A^T, upper triangle
        let mut c = out.c_filt[s];
        for i in 0..D {
            for j in i..D {
                let v = if j < 2 {
                    t[(i, j)] - dz * t[(i, j + 2)]
                } else {
                    let mut v = 0.0;
                    for k in 0..D {
                        v += t[(i, k)] * a[(j, k)];
                    }
                    v
                };
                c[(i, j)] += v;
            }
        }
        mirror_upper(&mut c);
        out.c[s] = c;
    }
    Ok(())
}

/// The two projections (position p and slope t along the axes e0, e1) at one site of
/// the split path (`smooth_split`), one lane per projection.
#[derive(Clone, Copy, Debug)]
struct ProjSite {
    /// the site's measurement of each projection, m = g p + e with var(e) = v
    /// (g = 0, m = 0, v = 1: none, which makes the update a no-op without a branch)
    g: [f64; 2],
    m: [f64; 2],
    v: [f64; 2],
    /// the transport to the next site: kink variance and affine part (p, t)
    lam: [f64; 2],
    bp: [f64; 2],
    bt: [f64; 2],
    /// predicted, filtered and smoothed (p, t, C_pp, C_pt, C_tt)
    pred: [[f64; 2]; 5],
    filt: [[f64; 2]; 5],
    smo: [[f64; 2]; 5],
    /// the smoother gain to the next site: rows (1, -dz), (a10, a11)
    gain: [[f64; 2]; 2],
    /// after `remove_prior_split`: w = Pi_s C_s e_p (the position column of C_{0,s}),
    /// (p, t) components, and K w
    pw: [[f64; 2]; 2],
    kw: [[f64; 2]; 2],
}

impl Default for ProjSite {
    fn default() -> Self {
        ProjSite { g: [0.0; 2], m: [0.0; 2], v: [1.0; 2], lam: [0.0; 2], bp: [0.0; 2], bt: [0.0; 2], pred: [[0.0; 2]; 5], filt: [[0.0; 2]; 5], smo: [[0.0; 2]; 5], gain: [[0.0; 2]; 2], pw: [[0.0; 2]; 2], kw: [[0.0; 2]; 2] }
    }
}

/// Whether a straight-line chain (D = 4) falls apart into two independent
/// two-state chains, and if so the axes (c, s): e0 = (c, s), e1 = (-s, c) in (x, y).
/// It does when, in one transverse basis,
/// - every kink covariance Q_t is diagonal (true for the Highland kinks of a straight
///   reference, Q_t ~ I + t t^T: axes along and across the slope t, the same at
///   every site),
/// - every site measures either nothing, a pixel (two rows on (x, y) with an
///   orthonormal 2 x 2 H and equal variances: isotropic, so diagonal in any basis) or
///   one row along an axis of the basis,
/// - the prior is isotropic in the transverse plane ([[a I, c I], [c I, b I]]).
/// A chain's builder that knows this sets `Chain::split` (the fit does; this check
/// costs as much as the split smoother itself, so `smooth` does not run it).
pub fn split_basis<const D: usize>(ch: &Chain<D>) -> Option<(f64, f64)> {
    let c0 = &ch.c0;
    if D != 4 || !ch.is_straight() {
        return None;
    }
    if c0[(0, 0)] != c0[(1, 1)] || c0[(2, 2)] != c0[(3, 3)] || c0[(0, 2)] != c0[(1, 3)] || c0[(0, 1)] != 0.0 || c0[(0, 3)] != 0.0 || c0[(1, 2)] != 0.0 || c0[(2, 3)] != 0.0 {
        return None;
    }
    // the principal axes of the first kink covariance
    let (mut c, mut s) = (1.0, 0.0);
    if let Some(q) = ch.qt.iter().find(|q| q[0] + q[2] > 0.0) {
        (s, c) = (0.5 * (2.0 * q[1]).atan2(q[0] - q[2])).sin_cos();
    }
    for &[a, o, b] in &ch.qt {
        // e0^T Q_t e1 must vanish (to rounding)
        if ((b - a) * c * s + o * (c * c - s * s)).abs() > 1e-13 * (a + b) {
            return None;
        }
    }
    for si in 0..ch.n_sites() {
        if let [u, w] = ch.rows_of(si) {
            let (hu, hw) = ((u.h[0], u.h[1]), (w.h[0], w.h[1]));
            let ortho = (hu.0 * hu.0 + hu.1 * hu.1 - 1.0).abs().max((hw.0 * hw.0 + hw.1 * hw.1 - 1.0).abs()).max((hu.0 * hw.0 + hu.1 * hw.1).abs());
            if u.v != w.v || !(ortho <= 1e-13) {
                return None;
            }
        }
    }
    let mut proj = Vec::new();
    split_prepare(ch, &mut proj, (c, s)).then_some((c, s))
}

/// The projections' measurements, kink variances and affine parts into `proj`, for
/// a chain that falls apart along the axes (c, s) (`split_basis`). False where a
/// site's rows do not fit (more than two, slope components, one row off the axes);
/// the rest (pixels isotropic, kinks and prior diagonal) is the caller's word.
fn split_prepare<const D: usize>(ch: &Chain<D>, proj: &mut Vec<ProjSite>, (c, s): (f64, f64)) -> bool {
    let n = ch.n_sites();
    proj.clear();
    proj.resize(n, ProjSite::default());
    let cs2 = 2.0 * c * s;
    let (cc, ss) = (c * c, s * s);
    for (k, &[a, o, b]) in ch.qt.iter().enumerate() {
        let bv = &ch.b[k];
        let ps = &mut proj[k];
        ps.lam = [cc * a + cs2 * o + ss * b, ss * a - cs2 * o + cc * b];
        ps.bp = [c * bv[0] + s * bv[1], c * bv[1] - s * bv[0]];
        ps.bt = [c * bv[2] + s * bv[3], c * bv[3] - s * bv[2]];
    }
    for (si, ps) in proj.iter_mut().enumerate() {
        match ch.rows_of(si) {
            [] => {}
            [u, w] => {
                if u.h[2] != 0.0 || u.h[3] != 0.0 || w.h[2] != 0.0 || w.h[3] != 0.0 {
                    return false;
                }
                // a pixel: (x, y) = H^T m, then its components along the axes
                let (gx, gy) = (u.h[0] * u.m + w.h[0] * w.m, u.h[1] * u.m + w.h[1] * w.m);
                ps.g = [1.0; 2];
                ps.m = [c * gx + s * gy, c * gy - s * gx];
                ps.v = [u.v; 2];
            }
            [r] => {
                if r.h[2] != 0.0 || r.h[3] != 0.0 {
                    return false;
                }
                let (g0, g1) = (c * r.h[0] + s * r.h[1], c * r.h[1] - s * r.h[0]);
                let tol = 1e-13 * (g0.abs() + g1.abs());
                let k = if g1.abs() <= tol {
                    0
                } else if g0.abs() <= tol {
                    1
                } else {
                    return false;
                };
                ps.g[k] = if k == 0 { g0 } else { g1 };
                ps.m[k] = r.m;
                ps.v[k] = r.v;
            }
            _ => return false,
        }
    }
    true
}

/// U diag(d0, d1) U^T with U = (e0 e1): (xx, xy, yy).
#[inline(always)]
fn rot2(cc: f64, ss: f64, cs: f64, d: [f64; 2]) -> [f64; 3] {
    [cc * d[0] + ss * d[1], cs * (d[0] - d[1]), ss * d[0] + cc * d[1]]
}

#[inline(always)]
fn put2<const D: usize>(m: &mut Matd<D>, i: usize, j: usize, b: [f64; 3], sym: bool) {
    m[(i, j)] = b[0];
    m[(i, j + 1)] = b[1];
    m[(i + 1, j)] = b[1];
    m[(i + 1, j + 1)] = b[2];
    if sym && i != j {
        m[(j, i)] = b[0];
        m[(j, i + 1)] = b[1];
        m[(j + 1, i)] = b[1];
        m[(j + 1, i + 1)] = b[2];
    }
}

/// Lane-wise a op b over the two projections.
macro_rules! lanes {
    (|$i:ident| $e:expr) => {
        [{
            let $i = 0;
            $e
        }, {
            let $i = 1;
            $e
        }]
    };
}

/// `smooth` for a chain that falls apart into two projections (`split_basis`): the
/// filter and smoother of each projection's (p, t) chain with 2 x 2 covariances, the
/// two side by side (their dependency chains overlap), the gain from the rank-1 form
/// of `smooth_straight` (A = F^-1 exactly without material); assembled into the
/// D = 4 states, covariances and gains. The same results as the D = 4 paths to
/// rounding, in a fraction of the operations.
fn smooth_split<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, (c, s): (f64, f64)) -> Result<(), KalmanError> {
    let n = ch.n_sites();
    let (x0, c0) = (&ch.x0, &ch.c0);
    let mut chi2 = [0.0; 2];
    let mut st: [[f64; 2]; 5] = [[c * x0[0] + s * x0[1], c * x0[1] - s * x0[0]], [c * x0[2] + s * x0[3], c * x0[3] - s * x0[2]], [c0[(0, 0)]; 2], [c0[(0, 2)]; 2], [c0[(2, 2)]; 2]];
    for si in 0..n {
        if si > 0 {
            let dz = ch.straight_dz[si - 1];
            let tr = &out.proj[si - 1];
            let [p, t, cpp, cpt, ctt] = st;
            // the sums ordered for a short dependency chain (the filter's recursion is
            // latency-bound): ctt enters through one multiply and two adds
            let ctl = lanes!(|i| ctt[i] + tr.lam[i]);
            let (dz2, dz_2) = (dz * dz, 2.0 * dz);
            st = [lanes!(|i| p[i] + dz * t[i] + tr.bp[i]), lanes!(|i| t[i] + tr.bt[i]), lanes!(|i| (cpp[i] + dz_2 * cpt[i]) + dz2 * ctl[i]), lanes!(|i| cpt[i] + dz * ctl[i]), ctl];
        }
        let ps = &mut out.proj[si];
        ps.pred = st;
        if ch.site_rows[si].0 != ch.site_rows[si].1 {
            let [p, t, cpp, cpt, ctt] = st;
            let (g, v) = (ps.g, ps.v);
            let sres = lanes!(|i| g[i] * g[i] * cpp[i] + v[i]);
            if !(sres[0] > 0.0 && sres[1] > 0.0) {
                return Err(KalmanError::NotPositiveDefinite(si));
            }
            let inv = lanes!(|i| 1.0 / sres[i]);
            let r = lanes!(|i| ps.m[i] - g[i] * p[i]);
            let k1 = lanes!(|i| (g[i] * cpt[i]) * inv[i]);
            // numerators formed while the division runs: one multiply after it
            st = [
                lanes!(|i| p[i] + (g[i] * cpp[i]) * inv[i] * r[i]),
                lanes!(|i| t[i] + k1[i] * r[i]),
                lanes!(|i| (cpp[i] * v[i]) * inv[i]),
                lanes!(|i| (cpt[i] * v[i]) * inv[i]),
                lanes!(|i| ctt[i] - (g[i] * g[i] * cpt[i] * cpt[i]) * inv[i]),
            ];
            chi2 = lanes!(|i| chi2[i] + r[i] * r[i] * inv[i]);
        }
        if !(st[2][0] > 0.0 && st[2][1] > 0.0 && st[4][0] > 0.0 && st[4][1] > 0.0) {
            return Err(KalmanError::NotPositiveDefinite(si));
        }
        ps.filt = st;
    }
    out.chi2 = chi2[0] + chi2[1];
    let (cc, ss, cs) = (c * c, s * s, c * s);
    let put = |x: &mut Vecd<D>, cm: &mut Matd<D>, sm: &[[f64; 2]; 5]| {
        x[0] = c * sm[0][0] - s * sm[0][1];
        x[1] = s * sm[0][0] + c * sm[0][1];
        x[2] = c * sm[1][0] - s * sm[1][1];
        x[3] = s * sm[1][0] + c * sm[1][1];
        put2(cm, 0, 0, rot2(cc, ss, cs, sm[2]), true);
        put2(cm, 0, 2, rot2(cc, ss, cs, sm[3]), true);
        put2(cm, 2, 2, rot2(cc, ss, cs, sm[4]), true);
    };
    let mut sm = out.proj[n - 1].filt;
    out.proj[n - 1].smo = sm;
    put(&mut out.x[n - 1], &mut out.c[n - 1], &sm);
    for si in (0..n - 1).rev() {
        let dz = ch.straight_dz[si];
        let ps = &out.proj[si];
        let [pp, tp, ppp, ppt, ptt] = out.proj[si + 1].pred;
        // A = F^-1 - G lam X^T with P X = F G = (dz, 1): rows (1, -dz), (a10, a11)
        let det = lanes!(|i| ppp[i] * ptt[i] - ppt[i] * ppt[i]);
        for i in 0..2 {
            if ps.lam[i] != 0.0 && !(det[i] > 0.0) {
                return Err(KalmanError::NotPositiveDefinite(si + 1));
            }
        }
        let w = lanes!(|i| if ps.lam[i] != 0.0 { ps.lam[i] / det[i] } else { 0.0 });
        let a10 = lanes!(|i| -w[i] * (ptt[i] * dz - ppt[i]));
        let a11 = lanes!(|i| 1.0 - w[i] * (ppp[i] - ppt[i] * dz));
        let [pf, tf, cpp, cpt, ctt] = ps.filt;
        let [psm, tsm, spp, spt, stt] = sm;
        let (dp, dt) = (lanes!(|i| psm[i] - pp[i]), lanes!(|i| tsm[i] - tp[i]));
        let (dpp, dpt, dtt) = (lanes!(|i| spp[i] - ppp[i]), lanes!(|i| spt[i] - ppt[i]), lanes!(|i| stt[i] - ptt[i]));
        // C = C_f + (A Delta) A^T
        let (t00, t01) = (lanes!(|i| dpp[i] - dz * dpt[i]), lanes!(|i| dpt[i] - dz * dtt[i]));
        let (t10, t11) = (lanes!(|i| a10[i] * dpp[i] + a11[i] * dpt[i]), lanes!(|i| a10[i] * dpt[i] + a11[i] * dtt[i]));
        sm = [
            lanes!(|i| pf[i] + dp[i] - dz * dt[i]),
            lanes!(|i| tf[i] + a10[i] * dp[i] + a11[i] * dt[i]),
            lanes!(|i| cpp[i] + t00[i] - dz * t01[i]),
            lanes!(|i| cpt[i] + t00[i] * a10[i] + t01[i] * a11[i]),
            lanes!(|i| ctt[i] + t10[i] * a10[i] + t11[i] * a11[i]),
        ];
        let a = &mut out.a[si];
        put2(a, 0, 0, [1.0, 0.0, 1.0], false);
        put2(a, 0, 2, [-dz, 0.0, -dz], false);
        put2(a, 2, 0, rot2(cc, ss, cs, a10), false);
        put2(a, 2, 2, rot2(cc, ss, cs, a11), false);
        put(&mut out.x[si], &mut out.c[si], &sm);
        out.proj[si].smo = sm;
        out.proj[si].gain = [a10, a11];
    }
    out.split = Some((c, s));
    out.prior_removed = false;
    Ok(())
}

impl<const D: usize> Smoothed<D> {
    /// Whether the last `smooth` took the split path (`smooth_split`).
    pub fn is_split(&self) -> bool {
        self.split.is_some()
    }

    /// After `remove_prior_split`: h C'_s h^T (the prior removed) of a row h on (x, y)
    /// at site s, from the projections: sum_k hp_k^2 (C_k,pp + w_k^T K_k w_k).
    #[inline]
    pub fn split_row_hch(&self, h: &Vecd<D>, s: usize) -> Option<f64> {
        let (c, sn) = self.split?;
        if !self.prior_removed {
            return None;
        }
        let ps = &self.proj[s];
        let hp = [c * h[0] + sn * h[1], c * h[1] - sn * h[0]];
        let d = lanes!(|i| ps.smo[2][i] + ps.pw[0][i] * ps.kw[0][i] + ps.pw[1][i] * ps.kw[1][i]);
        Some(hp[0] * hp[0] * d[0] + hp[1] * hp[1] * d[1])
    }

    /// After `remove_prior_split`: the state covariance at site 0 without the prior,
    /// C_00 + C_00 K C_00, from its projections.
    pub fn split_c00(&self) -> Option<Matd<D>> {
        let (c, s) = self.split?;
        if !self.prior_removed {
            return None;
        }
        let (cc, ss, cs) = (c * c, s * s, c * s);
        let mut m = Matd::<D>::zeros();
        put2(&mut m, 0, 0, rot2(cc, ss, cs, self.c00[0]), true);
        put2(&mut m, 0, 2, rot2(cc, ss, cs, self.c00[1]), true);
        put2(&mut m, 2, 2, rot2(cc, ss, cs, self.c00[2]), true);
        Some(m)
    }
}

/// The removal of the prior (x0, C0) from split-path results (see the fit's
/// `Workspace::remove_prior` for the D = 4 form): per projection, with 2 x 2
/// blocks, K = (C0 - C_00)^-1, the products Pi_s = A_0 ... A_{s-1}, the state
/// corrections C_s Pi_s^T d0 and the vectors g_a = Pi_s C_s h_a of every row, rotated
/// back to (x, y). Updates `sm.x` and `sm.chi2`, fills `prior_g` (one per row) and
/// returns K (D x D); None if C0 - C_00 is not positive definite.
pub fn remove_prior_split<const D: usize>(ch: &Chain<D>, sm: &mut Smoothed<D>, prior_g: &mut Vec<Vecd<D>>) -> Option<Matd<D>> {
    let (c, s) = sm.split?;
    let n = ch.n_sites();
    let (x0, c0) = (&ch.x0, &ch.c0);
    let (a0, c0pt, b0) = (c0[(0, 0)], c0[(0, 2)], c0[(2, 2)]);
    let xp0 = [[c * x0[0] + s * x0[1], c * x0[1] - s * x0[0]], [c * x0[2] + s * x0[3], c * x0[3] - s * x0[2]]];
    let [sp, st, spp, spt, stt] = sm.proj[0].smo;
    let (dpp, dpt, dtt) = (lanes!(|i| a0 - spp[i]), lanes!(|i| c0pt - spt[i]), lanes!(|i| b0 - stt[i]));
    let det = lanes!(|i| dpp[i] * dtt[i] - dpt[i] * dpt[i]);
    if !(dpp[0] > 0.0 && dpp[1] > 0.0 && det[0] > 0.0 && det[1] > 0.0) {
        return None;
    }
    let (kpp, kpt, ktt) = (lanes!(|i| dtt[i] / det[i]), lanes!(|i| -dpt[i] / det[i]), lanes!(|i| dpp[i] / det[i]));
    let (rp, rt) = (lanes!(|i| sp[i] - xp0[0][i]), lanes!(|i| st[i] - xp0[1][i]));
    let mut u = [lanes!(|i| kpp[i] * rp[i] + kpt[i] * rt[i]), lanes!(|i| kpt[i] * rp[i] + ktt[i] * rt[i])];
    // Pi per projection, row-major (00, 01, 10, 11)
    let mut pi = [[1.0; 2], [0.0; 2], [0.0; 2], [1.0; 2]];
    let rot = |p: [f64; 2], t: [f64; 2]| -> Vecd<D> {
        let mut v = Vecd::<D>::zeros();
        v[0] = c * p[0] - s * p[1];
        v[1] = s * p[0] + c * p[1];
        v[2] = c * t[0] - s * t[1];
        v[3] = s * t[0] + c * t[1];
        v
    };
    prior_g.clear();
    let mut dx0 = [[0.0; 2]; 2];
    for si in 0..n {
        if si > 0 {
            let dz = ch.straight_dz[si - 1];
            let [a10, a11] = sm.proj[si - 1].gain;
            let [p00, p01, p10, p11] = pi;
            pi = [lanes!(|i| p00[i] + p01[i] * a10[i]), lanes!(|i| p01[i] * a11[i] - p00[i] * dz), lanes!(|i| p10[i] + p11[i] * a10[i]), lanes!(|i| p11[i] * a11[i] - p10[i] * dz)];
            u = [lanes!(|i| u[0][i] + a10[i] * u[1][i]), lanes!(|i| a11[i] * u[1][i] - dz * u[0][i])];
        }
        let [_, _, cpp, cpt, ctt] = sm.proj[si].smo;
        let dx = [lanes!(|i| cpp[i] * u[0][i] + cpt[i] * u[1][i]), lanes!(|i| cpt[i] * u[0][i] + ctt[i] * u[1][i])];
        if si == 0 {
            dx0 = dx;
        }
        sm.x[si] += rot(dx[0], dx[1]);
        // w = Pi C e_p: g_a = Pi C h_a is hp_a w per projection (h on (x, y) only)
        let [p00, p01, p10, p11] = pi;
        let w = [lanes!(|i| p00[i] * cpp[i] + p01[i] * cpt[i]), lanes!(|i| p10[i] * cpp[i] + p11[i] * cpt[i])];
        let ps = &mut sm.proj[si];
        ps.pw = w;
        ps.kw = [lanes!(|i| kpp[i] * w[0][i] + kpt[i] * w[1][i]), lanes!(|i| kpt[i] * w[0][i] + ktt[i] * w[1][i])];
        let (ra, rb) = ch.site_rows[si];
        for row in &ch.rows[ra as usize..rb as usize] {
            // h on (x, y) only (`split_prepare`): its components along the axes
            let hp = [c * row.h[0] + s * row.h[1], c * row.h[1] - s * row.h[0]];
            prior_g.push(rot(lanes!(|i| hp[i] * w[0][i]), lanes!(|i| hp[i] * w[1][i])));
        }
    }
    sm.prior_removed = true;
    // chi2 without the prior: minus r^T (C0 + C'_00)^-1 r, r = x'_0 - x0 (as in the D = 4 form)
    let (r0p, r0t) = (lanes!(|i| rp[i] + dx0[0][i]), lanes!(|i| rt[i] + dx0[1][i]));
    for i in 0..2 {
        // C'_00 = C_00 + C_00 K C_00
        let (cpp, cpt, ctt) = (spp[i], spt[i], stt[i]);
        let (kc00, kc01, kc10, kc11) = (kpp[i] * cpp + kpt[i] * cpt, kpp[i] * cpt + kpt[i] * ctt, kpt[i] * cpp + ktt[i] * cpt, kpt[i] * cpt + ktt[i] * ctt);
        let c00 = [cpp + cpp * kc00 + cpt * kc10, cpt + cpp * kc01 + cpt * kc11, ctt + cpt * kc01 + ctt * kc11];
        for (k, v) in c00.into_iter().enumerate() {
            sm.c00[k][i] = v;
        }
        let (mpp, mpt, mtt) = (a0 + c00[0], c0pt + c00[1], b0 + c00[2]);
        let dm = mpp * mtt - mpt * mpt;
        if !(mpp > 0.0 && dm > 0.0) {
            return None;
        }
        sm.chi2 -= (mtt * r0p[i] * r0p[i] - 2.0 * mpt * r0p[i] * r0t[i] + mpp * r0t[i] * r0t[i]) / dm;
    }
    let (cc, ss, cs) = (c * c, s * s, c * s);
    let mut k = Matd::<D>::zeros();
    put2(&mut k, 0, 0, rot2(cc, ss, cs, kpp), true);
    put2(&mut k, 0, 2, rot2(cc, ss, cs, kpt), true);
    put2(&mut k, 2, 2, rot2(cc, ss, cs, ktt), true);
    Some(k)
}

/// A B for fixed-size square matrices, written out so that it inlines (nalgebra's
/// product is an out-of-line call in the hot loops).
#[inline(always)]
pub fn mat_mul<const D: usize>(a: &Matd<D>, b: &Matd<D>) -> Matd<D> {
    let mut o = Matd::<D>::zeros();
    for j in 0..D {
        for k in 0..D {
            let bkj = b[(k, j)];
            for i in 0..D {
                o[(i, j)] += a[(i, k)] * bkj;
            }
        }
    }
    o
}

/// A x, written out (see `mat_mul`).
#[inline(always)]
pub fn mat_vec<const D: usize>(a: &Matd<D>, x: &Vecd<D>) -> Vecd<D> {
    let mut o = Vecd::<D>::zeros();
    for k in 0..D {
        for i in 0..D {
            o[i] += a[(i, k)] * x[k];
        }
    }
    o
}

/// Solve P X = B (B with K columns) for symmetric positive-definite P, by
/// P = L D L^T (unit L; fixed size so the loops unroll, several times faster here
/// than nalgebra's generic decomposition): no square roots, one division per row,
/// which shortens the dependency chain that bounds the smoother's gains.
#[inline]
pub fn spd_solve<const D: usize, const K: usize>(p: &Matd<D>, b: &SMatrix<f64, D, K>) -> Option<SMatrix<f64, D, K>> {
    // l[i][j] (j < i) = L_ij d_j while building, then L_ij
    let mut l = [[0.0f64; D]; D];
    let mut d = [0.0f64; D];
    let mut inv_d = [0.0f64; D];
    for j in 0..D {
        let mut dj = p[(j, j)];
        for k in 0..j {
            dj -= l[j][k] * l[j][k] * d[k];
        }
        if !(dj > 0.0) {
            return None;
        }
        d[j] = dj;
        inv_d[j] = 1.0 / dj;
        for i in j + 1..D {
            let mut s = p[(i, j)];
            for k in 0..j {
                s -= l[i][k] * l[j][k] * d[k];
            }
            l[i][j] = s * inv_d[j];
        }
    }
    let mut x = *b;
    for c in 0..K {
        for i in 0..D {
            let mut s = x[(i, c)];
            for k in 0..i {
                s -= l[i][k] * x[(k, c)];
            }
            x[(i, c)] = s;
        }
        for i in (0..D).rev() {
            let mut s = x[(i, c)] * inv_d[i];
            for k in i + 1..D {
                s -= l[k][i] * x[(k, c)];
            }
            x[(i, c)] = s;
        }
    }
    Some(x)
}

impl<const D: usize> Smoothed<D> {
    /// cov(x_i, x_j) = A_i ... A_{j-1} C_j^n for i <= j (transpose for i > j).
    pub fn cross_covariance(&self, i: usize, j: usize) -> Matd<D> {
        if i > j {
            return self.cross_covariance(j, i).transpose();
        }
        let mut m = self.c[j];
        for s in (i..j).rev() {
            m = self.a[s] * m;
        }
        m
    }
}

/// H C H^T over all measurement rows (row-major, n_rows x n_rows) from the
/// global covariance, O(n_rows * n_sites * D^2): for each row a at site i the
/// row vector g = h_a A_i A_{i+1} ... is carried forward, and
/// (HCH)_ab = g . (C_j^n h_b) for each row b at site j > i.
pub fn hch<const D: usize>(ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, ch_buf: &mut Vec<Vecd<D>>) {
    let nr = ch.rows.len();
    out.clear();
    out.resize(nr * nr, 0.0);
    // C_j^n h_b for every row b
    ch_buf.clear();
    for s in 0..ch.n_sites() {
        for row in ch.rows_of(s) {
            ch_buf.push(row.c_h(&sm.c[s]));
        }
    }
    let n = ch.n_sites();
    for i in 0..n {
        let (ra, rb) = ch.site_rows[i];
        for a in ra as usize..rb as usize {
            // same site
            for b in a..rb as usize {
                let val = ch.rows[a].h.dot(&ch_buf[b]);
                out[a * nr + b] = val;
                out[b * nr + a] = val;
            }
            let mut g = [0.0f64; D];
            for k in 0..D {
                g[k] = ch.rows[a].h[k];
            }
            for j in i + 1..n {
                // g <- g A_{j-1}
                let am = &sm.a[j - 1];
                let mut gn = [0.0f64; D];
                for c in 0..D {
                    let mut acc = 0.0;
                    for k in 0..D {
                        acc += g[k] * am[(k, c)];
                    }
                    gn[c] = acc;
                }
                g = gn;
                let (ja, jb) = ch.site_rows[j];
                for b in ja as usize..jb as usize {
                    let cb = &ch_buf[b];
                    let mut val = 0.0;
                    for k in 0..D {
                        val += g[k] * cb[k];
                    }
                    out[a * nr + b] = val;
                    out[b * nr + a] = val;
                }
            }
        }
    }
}

/// `hch` for split-path results (`Smoothed::is_split`), with the seed prior removed
/// when `remove_prior_split` ran (then the same as `hch` plus the fit's
/// g_a^T K g_b term). The cross covariances are diagonal in the split basis, so
/// (H C H^T)_ab = sum_k hp_a,k hp_b,k c_k(i, j) with hp the rows' components along
/// the axes and c_k(i, j) = e_p^T A_k,i ... A_k,j-1 C_k,j e_p of projection k (plus
/// w_k,i^T K_k w_k,j): one 2-vector recursion per projection and site instead of one
/// D-vector per row. `ch_buf` holds the rows' hp. Results not on the split path go
/// to `hch` (no prior term, as there).
pub fn hch_split<const D: usize>(ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, ch_buf: &mut Vec<Vecd<D>>) {
    let Some((c, s)) = sm.split else {
        return hch(ch, sm, out, ch_buf);
    };
    let nr = ch.rows.len();
    out.clear();
    out.resize(nr * nr, 0.0);
    ch_buf.clear();
    for row in &ch.rows {
        let mut hp = Vecd::<D>::zeros();
        hp[0] = c * row.h[0] + s * row.h[1];
        hp[1] = c * row.h[1] - s * row.h[0];
        ch_buf.push(hp);
    }
    let prior = sm.prior_removed;
    let n = ch.n_sites();
    for i in 0..n {
        let (ra, rb) = ch.site_rows[i];
        if ra == rb {
            continue;
        }
        let pi = &sm.proj[i];
        // g = e_p^T A_i ... A_{j-1}, per projection
        let mut g = [[1.0; 2], [0.0; 2]];
        for j in i..n {
            let pj = &sm.proj[j];
            if j > i {
                let [a10, a11] = sm.proj[j - 1].gain;
                let dz = ch.straight_dz[j - 1];
                g = [lanes!(|k| g[0][k] + g[1][k] * a10[k]), lanes!(|k| g[1][k] * a11[k] - g[0][k] * dz)];
            }
            let (ja, jb) = ch.site_rows[j];
            if ja == jb {
                continue;
            }
            let [_, _, cpp, cpt, _] = pj.smo;
            let mut cv = lanes!(|k| g[0][k] * cpp[k] + g[1][k] * cpt[k]);
            if prior {
                cv = lanes!(|k| cv[k] + pi.pw[0][k] * pj.kw[0][k] + pi.pw[1][k] * pj.kw[1][k]);
            }
            for a in ra as usize..rb as usize {
                let ha = &ch_buf[a];
                let (wa0, wa1) = (ha[0] * cv[0], ha[1] * cv[1]);
                let b0 = if j == i { a } else { ja as usize };
                for b in b0..jb as usize {
                    let hb = &ch_buf[b];
                    let val = wa0 * hb[0] + wa1 * hb[1];
                    out[a * nr + b] = val;
                    out[b * nr + a] = val;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector, SymmetricEigen};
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
            ch.split = split_basis(&ch);
            assert!(ch.split.is_some(), "seed {seed}: not recognised as split");
            check_chain(&ch, 2);
            let (mut a, mut b) = (Smoothed::<4>::default(), Smoothed::<4>::default());
            smooth_paths(&ch, &mut a, true).unwrap();
            smooth_paths(&ch, &mut b, false).unwrap();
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
            hch_split(&ch, &a, &mut ha, &mut buf);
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
}
