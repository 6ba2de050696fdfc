//! The general path: any transport F, noise Q and measurement rows. Also the
//! D-dimensional forms of the prior removal and of the covariances, which the
//! straight path shares (the `Smoother` defaults).

use super::linalg::{mat_mul, mat_vec, mirror_upper, spd_solve, symmetrise};
use super::{Chain, KalmanError, Matd, Row, Smoothed, Smoother, TrackClass, Vecd};

/// The textbook filter and RTS smoother on full D x D matrices.
pub struct General;

impl<const D: usize> Smoother<D> for General {
    fn smooth(&self, ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
        let n = ch.n_sites();
        if n == 0 {
            return Err(KalmanError::Empty);
        }
        out.start(n, ch.rows.len());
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
        out.path = TrackClass::General;
        Ok(())
    }
}

/// The filter at site s from its prediction (x, c): store the prediction, apply the
/// site's rows as sequential scalar updates (for uncorrelated rows identical to the
/// joint update), check and store the filtered state.
#[inline(always)]
pub(super) fn filter_site<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>, s: usize, mut x: Vecd<D>, mut c: Matd<D>) -> Result<(), KalmanError> {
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

/// `Smoothed::remove_prior` on the D-dimensional results.
pub(super) fn remove_prior<const D: usize>(ch: &Chain<D>, sm: &mut Smoothed<D>) -> Option<()> {
    let n = ch.n_sites();
    let diff = ch.c0 - sm.c[0];
    sm.prior.k = spd_solve(&diff, &Matd::<D>::identity())?;
    let d0 = sm.prior.k * (sm.x[0] - ch.x0);
    sm.prior.g.clear();
    // C_{0,s} = Pi_s C_s with Pi_s = A_0 ... A_{s-1}: g_a = Pi_s (C_s h_a), and the
    // state correction C_{s,0} d0 = C_s u_s with u_s = Pi_s^T d0 (a vector recursion)
    let mut pi = Matd::<D>::identity();
    let mut u = d0;
    for s in 0..n {
        if s > 0 {
            let a = &sm.a[s - 1];
            pi = mat_mul(&pi, a);
            u = a.tr_mul(&u);
        }
        let c = &sm.c[s];
        let (ra, rb) = ch.site_rows[s];
        for r in ra..rb {
            sm.prior.g.push(mat_vec(&pi, &ch.rows[r as usize].c_h(c)));
        }
        let dx = mat_vec(c, &u);
        sm.x[s] += dx;
    }
    // chi2 of the hits and kinks alone: the prior acted as one more measurement of
    // x_0, which added r^T (C0 + C'_00)^-1 r with r = x'_0 - x0 (x', C' without it)
    let c00 = sm.c[0] + sm.c[0] * sm.prior.k * sm.c[0];
    let r0 = sm.x[0] - ch.x0;
    let wr0 = spd_solve(&(ch.c0 + c00), &r0)?;
    sm.chi2 -= r0.dot(&wr0);
    sm.prior.removed = true;
    Some(())
}

/// h C_s h^T of one row, plus g_a^T K g_a once the prior is removed.
pub(super) fn row_hch<const D: usize>(ch: &Chain<D>, sm: &Smoothed<D>, row: usize, site: usize) -> f64 {
    let r = &ch.rows[row];
    let v = r.dot(&r.c_h(&sm.c[site]));
    if !sm.prior.removed {
        return v;
    }
    let g = &sm.prior.g[row];
    v + g.dot(&(sm.prior.k * g))
}

/// The covariance of the state at site s: C_s, plus C_{s,0} K C_{0,s} once the prior
/// is removed.
pub(super) fn state_covariance<const D: usize>(sm: &Smoothed<D>, s: usize) -> Matd<D> {
    if !sm.prior.removed {
        return sm.c[s];
    }
    let mut pi = Matd::<D>::identity();
    for k in 0..s {
        pi *= sm.a[k];
    }
    let c0s = pi * sm.c[s];
    sm.c[s] + c0s.transpose() * sm.prior.k * c0s
}

/// H C H^T over all measurement rows (row-major, n_rows x n_rows) from the
/// global covariance, O(n_rows * n_sites * D^2): for each row a at site i the
/// row vector g = h_a A_i A_{i+1} ... is carried forward, and
/// (HCH)_ab = g . (C_j^n h_b) for each row b at site j > i.
pub(super) fn hch<const D: usize>(ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, ch_buf: &mut Vec<Vecd<D>>) {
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

/// `hch` plus the prior's term g_a^T K g_b once the prior is removed.
pub(super) fn hch_with_prior<const D: usize>(ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, buf: &mut Vec<Vecd<D>>) {
    hch(ch, sm, out, buf);
    if !sm.prior.removed {
        return;
    }
    let nr = ch.rows.len();
    for a in 0..nr {
        let kg = sm.prior.k * sm.prior.g[a];
        for b in a..nr {
            let v = sm.prior.g[b].dot(&kg);
            out[a * nr + b] += v;
            if b != a {
                out[b * nr + a] += v;
            }
        }
    }
}
