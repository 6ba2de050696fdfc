//! The rigid-body alignment derivative of a measurement (theory section 4), and
//! of the crossing point along the track (section 8: a sensor's kink moves with it).
//!
//! Written once over a scalar type: `f64` for the derivative itself, `Dual` for
//! its derivative along a direction in the track state (the marginal gradient
//! needs dD/dx, section 8), so that both are the same formulas.

use nalgebra::{Matrix3, Vector3};

pub use crate::dual::{Dual, Sc};
use crate::geometry::{MeasKind, Plane};

/// The rigid-body dofs of an alignable, in the contract's order: translations along
/// and rotations about the axes of its frame. The one definition (exported to Python).
pub const DOF_NAMES: [&str; 6] = ["Tx", "Ty", "Tz", "Rx", "Ry", "Rz"];
pub const NDOF: usize = DOF_NAMES.len();

/// d r / d(Tx, Ty, Tz, Rx, Ry, Rz) of the measured coordinate(s) of a plane
/// crossed by the (fixed) track state (x, y, tx, ty) at z, for a small rigid
/// move of the plane in the alignable frame (o, Q) per the contract:
/// p' = o + Q (dR (Q^T (p - o)) + t). The crossing point q moves in the plane's
/// local frame by -R^T P Delta, with Delta = Q (t + w x Q^T (q - o)) the
/// displacement of the plane at q and P = I - d n^T / (n.d) the projection
/// along the track onto the plane; r = m - h, so D = dh/d(u,v) R^T P Delta'.
///
/// `dz` (if given) receives dz_cross / dalpha = n.Delta' / (n.d): how far the
/// crossing point, and with it the plane's kink, moves along the track (in z).
/// `kind` None: a pure scatterer, only `dz`. Returns the number of rows, None if
/// the track runs parallel to the plane.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub fn derivative_g<T: Sc>(plane: &Plane, kind: Option<MeasKind>, s: [T; 4], z: f64, o: &Vector3<f64>, q_axes: &Matrix3<f64>, out: &mut [[T; NDOF]; 2], dz: Option<&mut [T; NDOF]>) -> Option<usize> {
    let r = &plane.rot;
    let n = [r[(0, 2)], r[(1, 2)], r[(2, 2)]];
    // the crossing point q relative to the plane's origin and the rows u, v of R^T P
    let cr = crate::geometry::crossing_g(plane, s, z)?;
    let (q, inv_nd, jp) = (cr.q, cr.inv_nd, cr.jp);
    // dDelta/d(t, w) = Q [I | -[l]x], l = Q^T (q + origin - o)
    let po = plane.origin - o;
    let qa = [q[0] + po.x, q[1] + po.y, q[2] + po.z];
    let l: [T; 3] = std::array::from_fn(|k| qa[0] * q_axes[(0, k)] + qa[1] * q_axes[(1, k)] + qa[2] * q_axes[(2, k)]);
    let zero = T::c(0.0);
    // [-l]x = [[0, l2, -l1], [-l2, 0, l0], [l1, -l0, 0]]
    let m = [[zero, l[2], -l[1]], [-l[2], zero, l[0]], [l[1], -l[0], zero]];
    // the translations' columns are the constants Q (kept in f64: on dual numbers a
    // product with a constant costs a third of a full one), the rotations' depend on q
    let mut drot = [[zero; 3]; 3];
    for i in 0..3 {
        for k in 0..3 {
            drot[i][k] = m[0][k] * q_axes[(i, 0)] + m[1][k] * q_axes[(i, 1)] + m[2][k] * q_axes[(i, 2)];
        }
    }
    if let Some(dz) = dz {
        for k in 0..3 {
            dz[k] = inv_nd * (q_axes[(0, k)] * n[0] + q_axes[(1, k)] * n[1] + q_axes[(2, k)] * n[2]);
            dz[3 + k] = (drot[0][k] * n[0] + drot[1][k] * n[1] + drot[2][k] * n[2]) * inv_nd;
        }
    }
    let Some(kind) = kind else {
        return Some(0);
    };
    // d(u,v)/dalpha = +(R^T P) dDelta/dalpha  (r = m - h and h moves by -R^T P Delta)
    let mut duv = [[zero; NDOF]; 2];
    for row in 0..2 {
        for k in 0..3 {
            duv[row][k] = jp[row][0] * q_axes[(0, k)] + jp[row][1] * q_axes[(1, k)] + jp[row][2] * q_axes[(2, k)];
            duv[row][3 + k] = jp[row][0] * drot[0][k] + jp[row][1] * drot[1][k] + jp[row][2] * drot[2][k];
        }
    }
    // a pixel or strip measures (u, v) or u itself: dh/d(u, v) is the identity
    if matches!(kind, MeasKind::Pixel | MeasKind::Strip) {
        let nrow = if kind == MeasKind::Pixel { 2 } else { 1 };
        out[..nrow].copy_from_slice(&duv[..nrow]);
        return Some(nrow);
    }
    let (u, v) = cr.uv(plane);
    // the chain rule through the measurement model: dh/dalpha = dh/d(u, v) d(u, v)/dalpha
    let (nrow, _, g) = kind.measure(u, v);
    for (row, o) in out.iter_mut().enumerate().take(nrow) {
        for k in 0..NDOF {
            o[k] = g[row][0] * duv[0][k] + g[row][1] * duv[1][k];
        }
    }
    Some(nrow)
}

/// `derivative_g` in f64, without the crossing shift.
pub fn derivative(plane: &Plane, kind: MeasKind, s: [f64; 4], z: f64, o: &Vector3<f64>, q_axes: &Matrix3<f64>, out: &mut [[f64; NDOF]; 2]) -> Option<usize> {
    derivative_g(plane, Some(kind), s, z, o, q_axes, out, None)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::{measure, Bounds};

    pub fn rot(a: f64, b: f64, c: f64) -> Matrix3<f64> {
        nalgebra::Rotation3::from_euler_angles(a, b, c).into_inner()
    }

    /// The contract's move p' = o + Q (dR (Q^T (p - o)) + t) applied to a plane.
    pub fn moved(pl: &Plane, o: &Vector3<f64>, q: &Matrix3<f64>, d: &[f64; 6]) -> Plane {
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
                let mut dz = [0.0; NDOF];
                let nr = derivative_g(&pl, Some(kind), state, z, o, q, &mut dd, Some(&mut dz)).unwrap();
                let h = |p: &Plane| {
                    let c = crate::geometry::cross(p, state[0], state[1], z, state[2], state[3]).unwrap();
                    let mut hv = [0.0; 2];
                    let mut dh = [[0.0; 4]; 2];
                    measure(kind, &c, &mut hv, &mut dh);
                    (hv, c.dz)
                };
                for k in 0..NDOF {
                    let eps = 1e-6;
                    let mut dp = [0.0; 6];
                    dp[k] = eps;
                    let mut dm = [0.0; 6];
                    dm[k] = -eps;
                    let ((hp, zp), (hm, zm)) = (h(&moved(&pl, o, q, &dp)), h(&moved(&pl, o, q, &dm)));
                    for r in 0..nr {
                        // r = m - h: dr/dalpha = -dh/dalpha
                        let fd = -(hp[r] - hm[r]) / (2.0 * eps);
                        assert!((fd - dd[r][k]).abs() < 1e-6 * (1.0 + fd.abs()), "{kind:?} dof {k} row {r}: fd {fd} vs {}", dd[r][k]);
                    }
                    // the crossing moves along the track by the z shift
                    let fdz = (zp - zm) / (2.0 * eps);
                    assert!((fdz - dz[k]).abs() < 1e-6 * (1.0 + fdz.abs()), "{kind:?} dof {k}: dz fd {fdz} vs {}", dz[k]);
                }
            }
        }
    }

    /// The Dual instance is the derivative of the f64 one along two state directions.
    #[test]
    fn dual_derivative_is_the_directional_derivative() {
        let state = [7.0, 11.0, 0.15, 0.22];
        let dir = [0.3, -0.7, 0.002, 0.004];
        let dir2 = [-0.2, 0.1, 0.003, -0.001];
        let z = 98.0;
        for kind in [MeasKind::Pixel, MeasKind::Strip, MeasKind::Radial, MeasKind::Azimuthal] {
            let pl = Plane::new(Vector3::new(0.5, -0.3, 100.0), rot(0.1, -0.2, 0.4), Some(kind), [0.01, 0.01], 0.0, Bounds::None);
            let (o, q) = (Vector3::new(-2.0, 4.0, 120.0), rot(0.3, 0.1, -1.2));
            let sd: [Dual<2>; 4] = std::array::from_fn(|i| Dual { v: state[i], d: [dir[i], dir2[i]] });
            let mut dd = [[Dual::<2>::default(); NDOF]; 2];
            let mut dz = [Dual::<2>::default(); NDOF];
            let nr = derivative_g(&pl, Some(kind), sd, z, &o, &q, &mut dd, Some(&mut dz)).unwrap();
            for (t, dirt) in [dir, dir2].iter().enumerate() {
            let at = |e: f64| {
                let s: [f64; 4] = std::array::from_fn(|i| state[i] + e * dirt[i]);
                let mut out = [[0.0; NDOF]; 2];
                let mut dz = [0.0; NDOF];
                derivative_g(&pl, Some(kind), s, z, &o, &q, &mut out, Some(&mut dz)).unwrap();
                (out, dz)
            };
            let eps = 1e-5;
            let ((p, zp), (m, zm)) = (at(eps), at(-eps));
            for k in 0..NDOF {
                for r in 0..nr {
                    let fd = (p[r][k] - m[r][k]) / (2.0 * eps);
                    assert!((fd - dd[r][k].d[t]).abs() < 1e-7 * (1.0 + fd.abs()), "{kind:?} dof {k} row {r}: {fd} vs {}", dd[r][k].d[t]);
                }
                let fd = (zp[k] - zm[k]) / (2.0 * eps);
                assert!((fd - dz[k].d[t]).abs() < 1e-7 * (1.0 + fd.abs()), "{kind:?} dz dof {k}: {fd} vs {}", dz[k].d[t]);
            }
            }
        }
    }
}
