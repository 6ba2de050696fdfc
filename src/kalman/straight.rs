//! The straight path: straight-line transports with kink noise (D >= 4, the first
//! four components x, y, tx, ty; see `Chain::straight_dz`).

use super::general::{filter_site, General};
use super::linalg::{mirror_upper, spd_solve};
use super::{Chain, KalmanError, Matd, Smoothed, Smoother, TrackClass};
use nalgebra::SMatrix;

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

/// The filter and smoother for a chain of straight-line transports with kink noise (D >= 4, the
/// first four components x, y, tx, ty; see `Chain::straight_dz`). Same results as
/// the general path to rounding, in fewer operations:
/// - prediction F C F^T by row and column additions;
/// - smoother gain without the D x D solve: with P = F C F^T + F G Q_t G^T F^T,
///   C F^T = F^-1 (P - Q), so A = C F^T P^-1 = F^-1 - G Q_t (P^-1 F G)^T: one
///   Cholesky of P, two solves for the columns F G, a rank-2 correction of F^-1
///   (A = F^-1 exactly where Q = 0);
/// - the gains in a loop of their own (independent per site);
/// - covariance updates on the upper triangle.
/// The prior removal and the covariances are the D-dimensional defaults.
pub struct Straight;

impl<const D: usize> Smoother<D> for Straight {
    fn smooth(&self, ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
        if !ch.is_straight() {
            return General.smooth(ch, out);
        }
        run(ch, out)
    }
}

/// The straight path on a chain known to be straight (`Chain::is_straight`).
pub(super) fn run<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
    let n = ch.n_sites();
    if n == 0 {
        return Err(KalmanError::Empty);
    }
    out.start(n, ch.rows.len());
    filter(ch, out)?;
    gains(ch, out)?;
    backward(ch, out);
    out.path = TrackClass::Straight;
    Ok(())
}

/// The filter: prediction F C F^T + Q by row and column additions (upper triangle).
#[inline(always)]
fn filter<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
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
    Ok(())
}

/// The smoother gains, A_{s-1} = F^-1 - G Q_t X^T with P_s X = F G.
#[inline(always)]
fn gains<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
    let n = ch.n_sites();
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
    Ok(())
}

/// The RTS smoother with the gains of `gains`.
#[inline(always)]
fn backward<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) {
    let n = ch.n_sites();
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
}
