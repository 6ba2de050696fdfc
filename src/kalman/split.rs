//! The split path: a straight chain (D = 4) that falls apart into two independent
//! two-state chains, one per projection on the axes e0 = (c, s), e1 = (-s, c),
//! fitted side by side with 2 x 2 covariances (theory.md section 9.3). Its results
//! are assembled into the D = 4 states, covariances and gains; the prior removal
//! and H C H^T stay in the projections.

use super::general;
use super::{Chain, KalmanError, Matd, Smoothed, Smoother, Straight, TrackClass, Vecd};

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

/// The split path's own results, kept in `Smoothed` between the smoother and the
/// covariance methods.
#[derive(Clone, Debug, Default)]
pub(super) struct Lanes {
    proj: Vec<ProjSite>,
    /// the axes (c, s) of the last split smoothing
    axes: (f64, f64),
    /// after the prior removal: C'_00 (the state covariance at site 0 without the
    /// prior) per projection: (pp, pt, tt)
    c00: [[f64; 2]; 3],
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

/// The filter and smoother for a chain that falls apart into two projections (`split_basis`): the
/// filter and smoother of each projection's (p, t) chain with 2 x 2 covariances, the
/// two side by side (their dependency chains overlap), the gain from the rank-1 form
/// of `smooth_straight` (A = F^-1 exactly without material); assembled into the
/// D = 4 states, covariances and gains. The same results as the D = 4 paths to
/// rounding, in a fraction of the operations.
/// A chain whose sites do not fit (`split_prepare`) goes to the straight path.
pub struct Split;

impl<const D: usize> Smoother<D> for Split {
    fn smooth(&self, ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
        match ch.class {
            TrackClass::Split(axes) if D == 4 && ch.is_straight() => run(ch, out, axes),
            _ => Straight.smooth(ch, out),
        }
    }

    /// The removal of the prior (x0, C0) from split-path results (see
    /// `general::remove_prior` for the D = 4 form): per projection, with 2 x 2
    /// blocks, K = (C0 - C_00)^-1, the products Pi_s = A_0 ... A_{s-1}, the state
    /// corrections C_s Pi_s^T d0 and the vectors g_a = Pi_s C_s h_a of every row, rotated
    /// back to (x, y). Updates `sm.x` and `sm.chi2`, fills `prior_g` (one per row) and
    /// returns K (D x D); None if C0 - C_00 is not positive definite.
    fn remove_prior(&self, ch: &Chain<D>, sm: &mut Smoothed<D>) -> Option<()> {
        let (c, s) = sm.lanes.axes;
        let n = ch.n_sites();
        let (x0, c0) = (&ch.x0, &ch.c0);
        let (a0, c0pt, b0) = (c0[(0, 0)], c0[(0, 2)], c0[(2, 2)]);
        let xp0 = [[c * x0[0] + s * x0[1], c * x0[1] - s * x0[0]], [c * x0[2] + s * x0[3], c * x0[3] - s * x0[2]]];
        let [sp, st, spp, spt, stt] = sm.lanes.proj[0].smo;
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
        sm.prior.g.clear();
        let mut dx0 = [[0.0; 2]; 2];
        for si in 0..n {
            if si > 0 {
                let dz = ch.straight_dz[si - 1];
                let [a10, a11] = sm.lanes.proj[si - 1].gain;
                let [p00, p01, p10, p11] = pi;
                pi = [lanes!(|i| p00[i] + p01[i] * a10[i]), lanes!(|i| p01[i] * a11[i] - p00[i] * dz), lanes!(|i| p10[i] + p11[i] * a10[i]), lanes!(|i| p11[i] * a11[i] - p10[i] * dz)];
                u = [lanes!(|i| u[0][i] + a10[i] * u[1][i]), lanes!(|i| a11[i] * u[1][i] - dz * u[0][i])];
            }
            let [_, _, cpp, cpt, ctt] = sm.lanes.proj[si].smo;
            let dx = [lanes!(|i| cpp[i] * u[0][i] + cpt[i] * u[1][i]), lanes!(|i| cpt[i] * u[0][i] + ctt[i] * u[1][i])];
            if si == 0 {
                dx0 = dx;
            }
            sm.x[si] += rot(dx[0], dx[1]);
            // w = Pi C e_p: g_a = Pi C h_a is hp_a w per projection (h on (x, y) only)
            let [p00, p01, p10, p11] = pi;
            let w = [lanes!(|i| p00[i] * cpp[i] + p01[i] * cpt[i]), lanes!(|i| p10[i] * cpp[i] + p11[i] * cpt[i])];
            let ps = &mut sm.lanes.proj[si];
            ps.pw = w;
            ps.kw = [lanes!(|i| kpp[i] * w[0][i] + kpt[i] * w[1][i]), lanes!(|i| kpt[i] * w[0][i] + ktt[i] * w[1][i])];
            let (ra, rb) = ch.site_rows[si];
            for row in &ch.rows[ra as usize..rb as usize] {
                // h on (x, y) only (`split_prepare`): its components along the axes
                let hp = [c * row.h[0] + s * row.h[1], c * row.h[1] - s * row.h[0]];
                sm.prior.g.push(rot(lanes!(|i| hp[i] * w[0][i]), lanes!(|i| hp[i] * w[1][i])));
            }
        }
        // chi2 without the prior: minus r^T (C0 + C'_00)^-1 r, r = x'_0 - x0 (as in the D = 4 form)
        let (r0p, r0t) = (lanes!(|i| rp[i] + dx0[0][i]), lanes!(|i| rt[i] + dx0[1][i]));
        for i in 0..2 {
            // C'_00 = C_00 + C_00 K C_00
            let (cpp, cpt, ctt) = (spp[i], spt[i], stt[i]);
            let (kc00, kc01, kc10, kc11) = (kpp[i] * cpp + kpt[i] * cpt, kpp[i] * cpt + kpt[i] * ctt, kpt[i] * cpp + ktt[i] * cpt, kpt[i] * cpt + ktt[i] * ctt);
            let c00 = [cpp + cpp * kc00 + cpt * kc10, cpt + cpp * kc01 + cpt * kc11, ctt + cpt * kc01 + ctt * kc11];
            for (k, v) in c00.into_iter().enumerate() {
                sm.lanes.c00[k][i] = v;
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
        sm.prior.k = k;
        sm.prior.removed = true;
        Some(())
    }

    /// h C'_s h^T of a row h on (x, y) at site s, from the projections:
    /// sum_k hp_k^2 (C_k,pp + w_k^T K_k w_k) once the prior is removed.
    fn row_hch(&self, ch: &Chain<D>, sm: &Smoothed<D>, row: usize, site: usize) -> f64 {
        if !sm.prior.removed {
            return general::row_hch(ch, sm, row, site);
        }
        let h = &ch.rows[row].h;
        let (c, sn) = sm.lanes.axes;
        let ps = &sm.lanes.proj[site];
        let hp = [c * h[0] + sn * h[1], c * h[1] - sn * h[0]];
        let d = lanes!(|i| ps.smo[2][i] + ps.pw[0][i] * ps.kw[0][i] + ps.pw[1][i] * ps.kw[1][i]);
        hp[0] * hp[0] * d[0] + hp[1] * hp[1] * d[1]
    }

    /// `hch` for split-path results (`Smoothed::is_split`), with the seed prior removed
    /// when `remove_prior_split` ran (then the same as `hch` plus the fit's
    /// g_a^T K g_b term). The cross covariances are diagonal in the split basis, so
    /// (H C H^T)_ab = sum_k hp_a,k hp_b,k c_k(i, j) with hp the rows' components along
    /// the axes and c_k(i, j) = e_p^T A_k,i ... A_k,j-1 C_k,j e_p of projection k (plus
    /// w_k,i^T K_k w_k,j): one 2-vector recursion per projection and site instead of one
    /// D-vector per row. `ch_buf` holds the rows' hp. Results not on the split path go
    /// to `hch` (no prior term, as there).
    fn hch(&self, ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, ch_buf: &mut Vec<Vecd<D>>) {
        let (c, s) = sm.lanes.axes;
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
        let prior = sm.prior.removed;
        let n = ch.n_sites();
        for i in 0..n {
            let (ra, rb) = ch.site_rows[i];
            if ra == rb {
                continue;
            }
            let pi = &sm.lanes.proj[i];
            // g = e_p^T A_i ... A_{j-1}, per projection
            let mut g = [[1.0; 2], [0.0; 2]];
            for j in i..n {
                let pj = &sm.lanes.proj[j];
                if j > i {
                    let [a10, a11] = sm.lanes.proj[j - 1].gain;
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

    /// At site 0 once the prior is removed: C_00 + C_00 K C_00 from its projections.
    fn state_covariance(&self, sm: &Smoothed<D>, s: usize) -> Matd<D> {
        if s != 0 || !sm.prior.removed {
            return general::state_covariance(sm, s);
        }
        let (c, s) = sm.lanes.axes;
        let (cc, ss, cs) = (c * c, s * s, c * s);
        let mut m = Matd::<D>::zeros();
        put2(&mut m, 0, 0, rot2(cc, ss, cs, sm.lanes.c00[0]), true);
        put2(&mut m, 0, 2, rot2(cc, ss, cs, sm.lanes.c00[1]), true);
        put2(&mut m, 2, 2, rot2(cc, ss, cs, sm.lanes.c00[2]), true);
        m
    }
}

/// The split path on a straight chain (D = 4) with the axes (c, s); one whose sites do
/// not fit (`split_prepare`) goes to the straight path.
pub(super) fn run<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, axes: (f64, f64)) -> Result<(), KalmanError> {
    let n = ch.n_sites();
    if n == 0 {
        return Err(KalmanError::Empty);
    }
    if !split_prepare(ch, &mut out.lanes.proj, axes) {
        return super::straight::run(ch, out);
    }
    out.start(n, ch.rows.len());
    let (c, s) = axes;
    out.chi2 = filter_lanes(ch, out, axes)?;
    backward_lanes(ch, out, axes)?;
    out.lanes.axes = (c, s);
    out.path = TrackClass::Split((c, s));
    Ok(())
}

/// The filter of both projections side by side; returns the chi2.
#[inline(always)]
fn filter_lanes<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, (c, s): (f64, f64)) -> Result<f64, KalmanError> {
    let n = ch.n_sites();
    let (x0, c0) = (&ch.x0, &ch.c0);
    let mut chi2 = [0.0; 2];
    let mut st: [[f64; 2]; 5] = [[c * x0[0] + s * x0[1], c * x0[1] - s * x0[0]], [c * x0[2] + s * x0[3], c * x0[3] - s * x0[2]], [c0[(0, 0)]; 2], [c0[(0, 2)]; 2], [c0[(2, 2)]; 2]];
    for si in 0..n {
        if si > 0 {
            let dz = ch.straight_dz[si - 1];
            let tr = &out.lanes.proj[si - 1];
            let [p, t, cpp, cpt, ctt] = st;
            // the sums ordered for a short dependency chain (the filter's recursion is
            // latency-bound): ctt enters through one multiply and two adds
            let ctl = lanes!(|i| ctt[i] + tr.lam[i]);
            let (dz2, dz_2) = (dz * dz, 2.0 * dz);
            st = [lanes!(|i| p[i] + dz * t[i] + tr.bp[i]), lanes!(|i| t[i] + tr.bt[i]), lanes!(|i| (cpp[i] + dz_2 * cpt[i]) + dz2 * ctl[i]), lanes!(|i| cpt[i] + dz * ctl[i]), ctl];
        }
        let ps = &mut out.lanes.proj[si];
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
    Ok(chi2[0] + chi2[1])
}

/// The smoother of both projections (the gain from the rank-1 form of the straight
/// path), assembled into the D = 4 states, covariances and gains.
#[inline(always)]
fn backward_lanes<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, (c, s): (f64, f64)) -> Result<(), KalmanError> {
    let n = ch.n_sites();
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
    let mut sm = out.lanes.proj[n - 1].filt;
    out.lanes.proj[n - 1].smo = sm;
    put(&mut out.x[n - 1], &mut out.c[n - 1], &sm);
    for si in (0..n - 1).rev() {
        let dz = ch.straight_dz[si];
        let ps = &out.lanes.proj[si];
        let [pp, tp, ppp, ppt, ptt] = out.lanes.proj[si + 1].pred;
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
        out.lanes.proj[si].smo = sm;
        out.lanes.proj[si].gain = [a10, a11];
    }
    Ok(())
}
