//! Transport of track states between z positions, and multiple-scattering noise.
//!
//! States are (x, y, tx, ty) without field and (x, y, tx, ty, q/p) in a field,
//! with z the independent variable. In a constant field the equations of
//! motion are integrated with Runge-Kutta 4; the Jacobian is obtained by
//! integrating the variational equations with the same stages, which gives the
//! exact derivative of the numerical map (not an approximation of it).

use nalgebra::{SMatrix, SVector, Vector3};

/// c in GeV / (T mm): curvature radius [mm] = p [GeV] / (KAPPA B [T])
pub const KAPPA: f64 = 0.299792458e-3;
/// Longest single RK4 step [mm]; error per step ~ (h/R)^5 R.
pub const MAX_STEP: f64 = 50.0;

pub type Vecd<const D: usize> = SVector<f64, D>;
pub type Matd<const D: usize> = SMatrix<f64, D, D>;

/// The longest transport in a field [mm] (100 m): farther, or NaN, gives a NaN state.
pub const MAX_TRANSPORT: f64 = 1e5;

/// Propagate state `x` from z0 to z1. Returns the state at z1 and the Jacobian.
/// D = 4: straight line (field ignored). D = 5: q/p in slot 4, field `b` in tesla.
pub fn propagate<const D: usize>(x: &Vecd<D>, z0: f64, z1: f64, b: Option<&Vector3<f64>>) -> (Vecd<D>, Matd<D>) {
    let dz = z1 - z0;
    match b {
        Some(b) if D == 5 && dz != 0.0 => {
            let Some((nsteps, h)) = rk4_steps(dz) else {
                return (Vecd::<D>::from_element(f64::NAN), Matd::<D>::from_element(f64::NAN));
            };
            let mut s = [x[0], x[1], x[2], x[3], x[4]];
            // the Jacobian's only moving part: rows x, y, tx, ty of the columns tx, ty,
            // q/p (a field does not depend on the position, and q/p is carried unchanged)
            let mut j = [[0.0; 3]; 4];
            j[2][0] = 1.0;
            j[3][1] = 1.0;
            for _ in 0..nsteps {
                rk4_step(&mut s, &mut j, h, b);
            }
            let mut out = Vecd::<D>::zeros();
            let mut jac = Matd::<D>::identity();
            for r in 0..5 {
                out[r] = s[r];
            }
            for r in 0..4 {
                for c in 0..3 {
                    jac[(r, 2 + c)] = j[r][c];
                }
            }
            (out, jac)
        }
        _ => straight(x, dz),
    }
}

/// The RK4 steps over dz: their number and length; None for a distance no detector has
/// (or NaN): no state then, rather than unbounded steps.
fn rk4_steps(dz: f64) -> Option<(usize, f64)> {
    if !(dz.abs() <= MAX_TRANSPORT) {
        return None;
    }
    let nsteps = (dz.abs() / MAX_STEP).ceil().max(1.0) as usize;
    Some((nsteps, dz / nsteps as f64))
}

/// The state at z1 alone (`propagate` without the Jacobian's variational equations).
pub fn propagate_state<const D: usize>(x: &Vecd<D>, z0: f64, z1: f64, b: Option<&Vector3<f64>>) -> Vecd<D> {
    let dz = z1 - z0;
    match b {
        Some(b) if D == 5 && dz != 0.0 => {
            let Some((nsteps, h)) = rk4_steps(dz) else {
                return Vecd::<D>::from_element(f64::NAN);
            };
            let mut s = [x[0], x[1], x[2], x[3], x[4]];
            for _ in 0..nsteps {
                rk4_state_step(&mut s, h, b);
            }
            let mut out = *x;
            for r in 0..5 {
                out[r] = s[r];
            }
            out
        }
        _ => {
            let mut out = *x;
            out[0] += x[2] * dz;
            out[1] += x[3] * dz;
            out
        }
    }
}

/// Straight-line transport over dz: x += tx dz, y += ty dz.
pub fn straight<const D: usize>(x: &Vecd<D>, dz: f64) -> (Vecd<D>, Matd<D>) {
    let mut out = *x;
    out[0] += x[2] * dz;
    out[1] += x[3] * dz;
    let mut f = Matd::<D>::identity();
    f[(0, 2)] = dz;
    f[(1, 3)] = dz;
    (out, f)
}

/// dx/dz of a state (the equations of motion) and its Jacobian: the straight line
/// (tx, ty, 0, 0) without a field or for D = 4.
pub fn motion<const D: usize>(x: &Vecd<D>, b: Option<&Vector3<f64>>) -> (Vecd<D>, Matd<D>) {
    let mut f = Vecd::<D>::zeros();
    let mut df = Matd::<D>::zeros();
    match b {
        Some(b) if D == 5 => {
            let (g, dg) = rhs(&[x[0], x[1], x[2], x[3], x[4]], b);
            for r in 0..5 {
                f[r] = g[r];
            }
            df[(0, 2)] = 1.0;
            df[(1, 3)] = 1.0;
            for r in 0..2 {
                for c in 0..3 {
                    df[(2 + r, 2 + c)] = dg[r][c];
                }
            }
        }
        _ => {
            f[0] = x[2];
            f[1] = x[3];
            df[(0, 2)] = 1.0;
            df[(1, 3)] = 1.0;
        }
    }
    (f, df)
}

/// Right-hand side ds/dz of the equations of motion and the moving part of its
/// Jacobian: rows tx, ty of the columns tx, ty, q/p (rows x, y are the slopes' unit
/// columns; nothing depends on the position, and q/p does not move).
fn rhs(s: &[f64; 5], b: &Vector3<f64>) -> ([f64; 5], [[f64; 3]; 2]) {
    let (tx, ty, qop) = (s[2], s[3], s[4]);
    let (n, a0, b0) = force(tx, ty, b);
    let (a, bb) = (n * a0, n * b0);
    let k = KAPPA * qop;
    let f = [tx, ty, k * a, k * bb, 0.0];
    let da_dtx = tx / n * a0 + n * (ty * b[0] - 2.0 * tx * b[1]);
    let da_dty = ty / n * a0 + n * (tx * b[0] + b[2]);
    let db_dtx = tx / n * b0 + n * (-ty * b[1] - b[2]);
    let db_dty = ty / n * b0 + n * (2.0 * ty * b[0] - tx * b[1]);
    (f, [[k * da_dtx, k * da_dty, KAPPA * a], [k * db_dtx, k * db_dty, KAPPA * bb]])
}

/// d/dz of the Jacobian's moving part J (rows x, y, tx, ty of the columns tx, ty, q/p)
/// at the state with derivatives `d`: the variational equations, in the block form.
#[inline(always)]
fn var_rhs(d: &[[f64; 3]; 2], j: &[[f64; 3]; 4]) -> [[f64; 3]; 4] {
    let mut o = [[0.0; 3]; 4];
    for c in 0..3 {
        o[0][c] = j[2][c];
        o[1][c] = j[3][c];
        let e4 = if c == 2 { 1.0 } else { 0.0 };
        for r in 0..2 {
            o[2 + r][c] = d[r][0] * j[2][c] + d[r][1] * j[3][c] + d[r][2] * e4;
        }
    }
    o
}

fn rk4_step(s: &mut [f64; 5], j: &mut [[f64; 3]; 4], h: f64, b: &Vector3<f64>) {
    let addj = |j: &[[f64; 3]; 4], k: &[[f64; 3]; 4], c: f64| -> [[f64; 3]; 4] {
        let mut o = *j;
        for r in 0..4 {
            for q in 0..3 {
                o[r][q] += c * k[r][q];
            }
        }
        o
    };
    let (k1, d1) = rhs(s, b);
    let j1 = var_rhs(&d1, j);
    let s2 = axpy5(s, &k1, 0.5 * h);
    let (k2, d2) = rhs(&s2, b);
    let j2 = var_rhs(&d2, &addj(j, &j1, 0.5 * h));
    let s3 = axpy5(s, &k2, 0.5 * h);
    let (k3, d3) = rhs(&s3, b);
    let j3 = var_rhs(&d3, &addj(j, &j2, 0.5 * h));
    let s4 = axpy5(s, &k3, h);
    let (k4, d4) = rhs(&s4, b);
    let j4 = var_rhs(&d4, &addj(j, &j3, h));
    for i in 0..5 {
        s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    for r in 0..4 {
        for q in 0..3 {
            j[r][q] += h / 6.0 * (j1[r][q] + 2.0 * j2[r][q] + 2.0 * j3[r][q] + j4[r][q]);
        }
    }
}

/// One RK4 step of the state alone: the same stages as `rk4_step`, so the same numbers.
fn rk4_state_step(s: &mut [f64; 5], h: f64, b: &Vector3<f64>) {
    let k1 = rhs_state(s, b);
    let k2 = rhs_state(&axpy5(s, &k1, 0.5 * h), b);
    let k3 = rhs_state(&axpy5(s, &k2, 0.5 * h), b);
    let k4 = rhs_state(&axpy5(s, &k3, h), b);
    for i in 0..5 {
        s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

/// ds/dz alone (as `rhs`).
fn rhs_state(s: &[f64; 5], b: &Vector3<f64>) -> [f64; 5] {
    let (tx, ty, qop) = (s[2], s[3], s[4]);
    let (n, a0, b0) = force(tx, ty, b);
    let k = KAPPA * qop;
    [tx, ty, k * (n * a0), k * (n * b0), 0.0]
}

/// The Lorentz force in the z parametrisation: |d| = sqrt(1 + tx^2 + ty^2) and the
/// factors of dtx/dz = kappa q/p |d| a0, dty/dz = kappa q/p |d| b0.
#[inline(always)]
fn force(tx: f64, ty: f64, b: &Vector3<f64>) -> (f64, f64, f64) {
    let n = (1.0 + tx * tx + ty * ty).sqrt();
    let a0 = tx * ty * b[0] - (1.0 + tx * tx) * b[1] + ty * b[2];
    let b0 = (1.0 + ty * ty) * b[0] - tx * ty * b[1] - tx * b[2];
    (n, a0, b0)
}

/// s + c k
#[inline(always)]
fn axpy5(s: &[f64; 5], k: &[f64; 5], c: f64) -> [f64; 5] {
    let mut o = *s;
    for i in 0..5 {
        o[i] += c * k[i];
    }
    o
}

/// Highland: the width of the projected scattering angle [rad].
/// `x` is the path through the material in radiation lengths.
pub fn highland_theta0(p: f64, mass: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let beta = p / (p * p + mass * mass).sqrt();
    13.6e-3 / (beta * p) * x.sqrt() * (1.0 + 0.038 * x.ln())
}

/// Covariance of the slopes (tx, ty) from a thin scatterer with projected width theta0.
pub fn slope_noise(tx: f64, ty: f64, theta0: f64) -> [[f64; 2]; 2] {
    slope_noise_var(tx, ty, theta0 * theta0)
}

/// `slope_noise` from theta0^2.
pub fn slope_noise_var(tx: f64, ty: f64, t2: f64) -> [[f64; 2]; 2] {
    let n2 = 1.0 + tx * tx + ty * ty;
    [[t2 * (1.0 + tx * tx) * n2, t2 * tx * ty * n2], [t2 * tx * ty * n2, t2 * (1.0 + ty * ty) * n2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RK4 in a field along y against an independent integration of the Lorentz force.
    #[test]
    fn rk4_matches_helix_in_uniform_field() {
        let by = 1.1;
        let b = Vector3::new(0.0, by, 0.0);
        let (p, q) = (1.5, 1.0);
        let x0 = SVector::<f64, 5>::new(1.0, 2.0, 0.05, 0.02, q / p);
        let (x1, _) = propagate(&x0, 0.0, 800.0, Some(&b));
        // Independent check: integrate the Lorentz force in the path length with a tiny
        // midpoint step (not the z-parametrised equations the propagator uses).
        let dir = Vector3::new(0.05, 0.02, 1.0).normalize();
        let mut pos = Vector3::new(1.0, 2.0, 0.0);
        let mut d = dir;
        let ds = 0.001;
        let kq = KAPPA * q / p;
        while pos.z < 800.0 {
            let step = if pos.z + d.z * ds > 800.0 { (800.0 - pos.z) / d.z } else { ds };
            // midpoint rule on the Lorentz force dd/ds = kq d x B
            let dm = d + d.cross(&b) * (kq * step * 0.5);
            pos += dm * step;
            d += dm.cross(&b) * (kq * step);
            d /= d.norm();
        }
        assert!((x1[0] - pos.x).abs() < 1e-5, "{} {}", x1[0], pos.x);
        assert!((x1[1] - pos.y).abs() < 1e-5);
        assert!((x1[2] - d.x / d.z).abs() < 1e-7);
        assert!((x1[3] - d.y / d.z).abs() < 1e-7);
    }

    #[test]
    fn rk4_jacobian_matches_finite_differences() {
        let b = Vector3::new(0.2, -0.4, 1.1);
        let x0 = SVector::<f64, 5>::new(1.0, -2.0, 0.2, -0.15, -0.7);
        let (_, jac) = propagate(&x0, 10.0, 230.0, Some(&b));
        for c in 0..5 {
            let eps = 1e-6;
            let mut xp = x0;
            xp[c] += eps;
            let mut xm = x0;
            xm[c] -= eps;
            let (fp, _) = propagate(&xp, 10.0, 230.0, Some(&b));
            let (fm, _) = propagate(&xm, 10.0, 230.0, Some(&b));
            for r in 0..5 {
                let fd = (fp[r] - fm[r]) / (2.0 * eps);
                assert!((fd - jac[(r, c)]).abs() < 1e-6 * (1.0 + fd.abs()), "J[{r},{c}] {fd} vs {}", jac[(r, c)]);
            }
        }
    }

    #[test]
    fn highland_reference_value() {
        // 1 GeV/c, beta ~ 1 (mass 0), 1% X0: 13.6e-3 * 0.1 * (1 - 0.038 * 4.605) = 1.1220e-3
        let t = highland_theta0(1.0, 0.0, 0.01);
        assert!((t - 13.6e-3 * 0.1 * (1.0 + 0.038 * (0.01f64).ln())).abs() < 1e-15);
        assert!((t - 1.1220e-3).abs() < 1e-6);
    }
}
