//! Detector planes, crossings of a track with a plane, and the measurement of a
//! crossing (the models themselves are in `measurement.rs`).
//!
//! A plane has origin `o` and rotation `R` whose columns are the local axes
//! u, v, w (w the normal; the sensor is w = 0). A track state at a site is
//! (x, y, tx, ty[, q/p]) at some z; the measured coordinates are those of the
//! point where the state's tangent line crosses the plane. With the site z
//! chosen as the reference crossing (see `fit`), this is exact at the solution
//! also in a field.

use nalgebra::{Matrix3, Vector3};

pub use crate::measurement::MeasKind;

/// Acceptance of a plane in its local frame.
#[derive(Clone, Copy, Debug)]
pub enum Bounds {
    None,
    /// u in [u0, u1], v in [v0, v1] (infinite where not given)
    Box { u: [f64; 2], v: [f64; 2] },
    /// r in [r0, r1], phi in [p0, p1]
    Polar { r: [f64; 2], phi: [f64; 2] },
}

impl Bounds {
    pub fn contains(&self, u: f64, v: f64) -> bool {
        match *self {
            Bounds::None => true,
            Bounds::Box { u: bu, v: bv } => u >= bu[0] && u <= bu[1] && v >= bv[0] && v <= bv[1],
            Bounds::Polar { r: br, phi: bp } => {
                let r2 = u * u + v * v;
                if r2 < br[0] * br[0] || r2 > br[1] * br[1] {
                    return false;
                }
                bp[1] - bp[0] >= std::f64::consts::TAU || phi_in(v.atan2(u), bp)
            }
        }
    }
}

/// phi in [p0, p1] modulo 2 pi.
fn phi_in(phi: f64, p: [f64; 2]) -> bool {
    let two_pi = std::f64::consts::TAU;
    if p[1] - p[0] >= two_pi {
        return true;
    }
    let d = (phi - p[0]).rem_euclid(two_pi);
    d <= p[1] - p[0]
}

#[derive(Clone, Debug)]
pub struct Plane {
    pub origin: Vector3<f64>,
    /// columns: local u, v, w in global coordinates
    pub rot: Matrix3<f64>,
    /// None: a pure scatterer
    pub kind: Option<MeasKind>,
    pub sigma: [f64; 2],
    pub x_over_x0: f64,
    pub bounds: Bounds,
}

impl Plane {
    pub fn new(origin: Vector3<f64>, rot: Matrix3<f64>, kind: Option<MeasKind>, sigma: [f64; 2], x_over_x0: f64, bounds: Bounds) -> Plane {
        Plane { origin, rot, kind, sigma, x_over_x0, bounds }
    }
    #[inline]
    pub fn normal(&self) -> Vector3<f64> {
        self.rot.column(2).into_owned()
    }

    /// The largest |z - origin z| of a point of the plane within its bounds (infinite
    /// for an unbounded plane that is not perpendicular to z).
    pub fn z_extent(&self) -> f64 {
        let (ru, rv) = (self.rot[(2, 0)].abs(), self.rot[(2, 1)].abs());
        if ru < 1e-15 && rv < 1e-15 {
            return 0.0;
        }
        match self.bounds {
            Bounds::None => f64::INFINITY,
            Bounds::Box { u, v } => ru * u[0].abs().max(u[1].abs()) + rv * v[0].abs().max(v[1].abs()),
            Bounds::Polar { r, .. } => r[1].abs() * (ru * ru + rv * rv).sqrt(),
        }
    }
}

#[derive(Clone, Debug)]
pub struct Detector {
    pub planes: Vec<Plane>,
    /// constant field in tesla; None: no field (straight tracks, 4-parameter states)
    pub field: Option<Vector3<f64>>,
    /// indices of the planes with material, sorted by the z of their origin: the only
    /// planes a track's material scan visits
    material: Vec<usize>,
    material_z: Vec<f64>,
    /// how far (in z) any point of a material plane can lie from its origin's z
    material_dz: f64,
    /// per plane: a pixel plane normal to z (exactly) whose (u, v) axes are orthonormal
    /// in (x, y) to rounding: its isotropic hits keep the fit's projections apart
    pixel_xy: Vec<bool>,
}

impl Detector {
    pub fn new(planes: Vec<Plane>, field: Option<Vector3<f64>>) -> Detector {
        let mut material: Vec<usize> = planes.iter().enumerate().filter(|(_, p)| p.x_over_x0 > 0.0).map(|(i, _)| i).collect();
        material.sort_by(|&a, &b| planes[a].origin.z.partial_cmp(&planes[b].origin.z).unwrap_or(std::cmp::Ordering::Equal));
        let material_z = material.iter().map(|&i| planes[i].origin.z).collect();
        let material_dz = material.iter().map(|&i| planes[i].z_extent()).fold(0.0, f64::max);
        let pixel_xy = planes
            .iter()
            .map(|p| {
                let r = &p.rot;
                let ortho = (r[(0, 0)] * r[(0, 0)] + r[(1, 0)] * r[(1, 0)] - 1.0).abs().max((r[(0, 1)] * r[(0, 1)] + r[(1, 1)] * r[(1, 1)] - 1.0).abs()).max((r[(0, 0)] * r[(0, 1)] + r[(1, 0)] * r[(1, 1)]).abs());
                p.kind == Some(MeasKind::Pixel) && r[(0, 2)] == 0.0 && r[(1, 2)] == 0.0 && r[(2, 0)] == 0.0 && r[(2, 1)] == 0.0 && ortho <= 1e-13
            })
            .collect();
        Detector { planes, field, material, material_z, material_dz, pixel_xy }
    }
    /// Whether plane i is a pixel plane normal to z with orthonormal (u, v) in (x, y).
    #[inline]
    pub fn pixel_xy(&self, i: usize) -> bool {
        self.pixel_xy[i]
    }
    /// The planes with material that can be crossed between z1 and z2 (a superset).
    pub fn material_between(&self, z1: f64, z2: f64) -> impl Iterator<Item = (usize, &Plane)> {
        let (lo, hi) = (z1.min(z2) - self.material_dz, z1.max(z2) + self.material_dz);
        let a = self.material_z.partition_point(|&z| z < lo);
        let b = self.material_z.partition_point(|&z| z <= hi);
        self.material[a..b.max(a)].iter().map(move |&i| (i, &self.planes[i]))
    }
}

/// Where the tangent line of a state crosses a plane, with derivatives.
#[derive(Clone, Copy, Debug)]
pub struct Crossing {
    /// global crossing point
    pub point: Vector3<f64>,
    /// local (u, v) of the crossing
    pub uv: [f64; 2],
    /// d(u, v)/d(x, y, tx, ty) (rows u and v)
    pub duv: [[f64; 4]; 2],
    /// path parameter: z_cross - z_state
    pub dz: f64,
}

/// Intersect the line p + s d, p = (x, y, z), d = (tx, ty, 1), with the plane.
/// Returns None if the line runs (almost) parallel to the plane.
#[inline]
pub fn cross(plane: &Plane, x: f64, y: f64, z: f64, tx: f64, ty: f64) -> Option<Crossing> {
    let r = &plane.rot;
    let n = Vector3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]);
    let nd = n.x * tx + n.y * ty + n.z;
    // |n.d| < 1e-9 |d| without the square root
    if nd * nd < 1e-18 * (1.0 + tx * tx + ty * ty) {
        return None;
    }
    let inv_nd = 1.0 / nd;
    let rel = Vector3::new(x, y, z) - plane.origin;
    let s = -n.dot(&rel) * inv_nd;
    let q = rel + Vector3::new(tx, ty, 1.0) * s; // crossing point relative to the origin
    let (u, v) = (r[(0, 0)] * q.x + r[(1, 0)] * q.y + r[(2, 0)] * q.z, r[(0, 1)] * q.x + r[(1, 1)] * q.y + r[(2, 1)] * q.z);
    // dq/d(x, y) = P e_{x,y}, P = I - d n^T / (n.d); dq/d(tx, ty) = s P e_{x,y}.
    // d(u, v) = first two rows of R^T dq.
    let du_dd = [r[(0, 0)] * tx + r[(1, 0)] * ty + r[(2, 0)], r[(0, 1)] * tx + r[(1, 1)] * ty + r[(2, 1)]]; // R^T d
    let mut duv = [[0.0; 4]; 2];
    for c in 0..2 {
        let nc = n[c] * inv_nd;
        for row in 0..2 {
            let val = r[(c, row)] - du_dd[row] * nc;
            duv[row][c] = val;
            duv[row][c + 2] = s * val;
        }
    }
    Some(Crossing { point: plane.origin + q, uv: [u, v], duv, dz: s })
}

/// Where the tangent line crosses the plane: (z of the crossing, local u, v),
/// without derivatives (for acceptance tests).
#[inline]
pub fn cross_uv(plane: &Plane, x: f64, y: f64, z: f64, tx: f64, ty: f64) -> Option<(f64, f64, f64)> {
    let r = &plane.rot;
    let (nx, ny, nz) = (r[(0, 2)], r[(1, 2)], r[(2, 2)]);
    let nd = nx * tx + ny * ty + nz;
    if nd * nd < 1e-18 * (1.0 + tx * tx + ty * ty) {
        return None;
    }
    let (rx, ry, rz) = (x - plane.origin.x, y - plane.origin.y, z - plane.origin.z);
    let s = -(nx * rx + ny * ry + nz * rz) / nd;
    let (qx, qy, qz) = (rx + tx * s, ry + ty * s, rz + s);
    let u = r[(0, 0)] * qx + r[(1, 0)] * qy + r[(2, 0)] * qz;
    let v = r[(0, 1)] * qx + r[(1, 1)] * qy + r[(2, 1)] * qz;
    Some((z + s, u, v))
}

/// Measured value(s) of a crossing and their derivatives d h / d(x, y, tx, ty)
/// (the kind's model, `measurement.rs`, chained with d(u, v)/d(x, y, tx, ty)).
/// Returns the number of coordinates (1 or 2).
#[inline]
pub fn measure(kind: MeasKind, c: &Crossing, h: &mut [f64; 2], dh: &mut [[f64; 4]; 2]) -> usize {
    let (k, hv, g) = kind.measure(c.uv[0], c.uv[1]);
    for row in 0..k {
        h[row] = hv[row];
        for i in 0..4 {
            dh[row][i] = g[row][0] * c.duv[0][i] + g[row][1] * c.duv[1][i];
        }
    }
    k
}

/// The crossing of the line (x, y, tx, ty at z) with a plane in any scalar type (on dual
/// numbers: its derivatives along the dual directions): `q` the crossing point relative
/// to the plane's origin, `sp` = z_cross - z, `inv_nd` = 1 / n.d (d = (tx, ty, 1)), `jp`
/// the rows u, v of R^T P, P = I - d n^T / n.d (d(u, v)/d(x, y, z) of a point moved with
/// the line; d/d(tx, ty) is sp times the first two columns).
pub struct CrossingG<T> {
    pub q: [T; 3],
    pub sp: T,
    pub inv_nd: T,
    pub jp: [[T; 3]; 2],
}

impl<T: crate::dual::Sc> CrossingG<T> {
    /// The local (u, v) of the crossing.
    #[inline(always)]
    pub fn uv(&self, plane: &Plane) -> (T, T) {
        let (r, q) = (&plane.rot, &self.q);
        (q[0] * r[(0, 0)] + q[1] * r[(1, 0)] + q[2] * r[(2, 0)], q[0] * r[(0, 1)] + q[1] * r[(1, 1)] + q[2] * r[(2, 1)])
    }
}

/// `CrossingG` of the line (x, y, tx, ty) = s at z, None if it runs (almost) parallel
/// to the plane (|n.d| < 1e-9 |d|, as `cross`).
#[inline(always)]
pub fn crossing_g<T: crate::dual::Sc>(plane: &Plane, s: [T; 4], z: f64) -> Option<CrossingG<T>> {
    let r = &plane.rot;
    let n = [r[(0, 2)], r[(1, 2)], r[(2, 2)]];
    let (tx, ty) = (s[2], s[3]);
    let nd = tx * n[0] + ty * n[1] + n[2];
    let ndv = nd.val();
    if ndv * ndv < 1e-18 * (1.0 + tx.val() * tx.val() + ty.val() * ty.val()) {
        return None;
    }
    let inv_nd = T::c(1.0) / nd;
    // q = rel + d sp, sp = -n.rel / n.d
    let rel = [s[0] + (-plane.origin.x), s[1] + (-plane.origin.y), T::c(z - plane.origin.z)];
    let sp = -(rel[0] * n[0] + rel[1] * n[1] + rel[2] * n[2]) * inv_nd;
    let q = [rel[0] + tx * sp, rel[1] + ty * sp, rel[2] + sp];
    let mut jp = [[T::c(0.0); 3]; 2];
    for (row, jr) in jp.iter_mut().enumerate() {
        let rd = tx * r[(0, row)] + ty * r[(1, row)] + r[(2, row)];
        for k in 0..3 {
            jr[k] = -(rd * inv_nd * n[k]) + r[(k, row)];
        }
    }
    Some(CrossingG { q, sp, inv_nd, jp })
}

/// dh/d(x, y, tx, ty) of the measurement of a state given at z, as `cross` and
/// `measure` form it, in any scalar type: on dual numbers it gives the curvature of
/// the measurement (the second derivatives of h, for the marginal gradient's
/// curvature term). (rows, gradient), None if the line runs parallel to the plane.
#[inline]
pub fn measure_gradient<T: crate::dual::Sc>(plane: &Plane, kind: MeasKind, s: [T; 4], z: f64) -> Option<(usize, [[T; 4]; 2])> {
    let c = crossing_g(plane, s, z)?;
    let (u, v) = c.uv(plane);
    let zero = T::c(0.0);
    // d(u, v)/d(x, y) from R^T P; d/d(tx, ty) is sp times it
    let duv: [[T; 4]; 2] = std::array::from_fn(|row| std::array::from_fn(|i| if i < 2 { c.jp[row][i] } else { c.sp * c.jp[row][i - 2] }));
    let (k, _, g) = kind.measure(u, v);
    let mut out = [[zero; 4]; 2];
    for row in 0..k {
        for i in 0..4 {
            out[row][i] = g[row][0] * duv[0][i] + g[row][1] * duv[1][i];
        }
    }
    Some((k, out))
}

/// Wrap an angle difference into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    // the usual case (a residual) needs no fmod, and stays exact
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        return a;
    }
    let two_pi = std::f64::consts::TAU;
    let mut d = a.rem_euclid(two_pi);
    if d > std::f64::consts::PI {
        d -= two_pi;
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_into_minus_pi_pi() {
        use std::f64::consts::{PI, TAU};
        for a in [0.0, 1e-3, -1e-3, 3.0, -3.0, PI] {
            assert_eq!(wrap_angle(a), a, "{a}"); // unchanged inside (-pi, pi]
        }
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        for a in [4.0, -4.0, 7.0 * PI + 0.25, -9.5, 100.0] {
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            let k = ((a - w) / TAU).round();
            assert!((a - w - k * TAU).abs() < 1e-12, "{a} -> {w}");
        }
    }

    fn tilted_plane(kind: MeasKind) -> Plane {
        let rot = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.7).into_inner();
        Plane {
            origin: Vector3::new(1.0, -2.0, 50.0),
            rot,
            kind: Some(kind),
            sigma: [0.01, 0.01],
            x_over_x0: 0.0,
            bounds: Bounds::None,
        }
    }

    #[test]
    fn crossing_lies_on_plane_and_line() {
        let pl = tilted_plane(MeasKind::Pixel);
        let c = cross(&pl, 3.0, 4.0, 40.0, 0.1, -0.05).unwrap();
        assert!(pl.normal().dot(&(c.point - pl.origin)).abs() < 1e-12);
        let expect = Vector3::new(3.0 + 0.1 * c.dz, 4.0 - 0.05 * c.dz, 40.0 + c.dz);
        assert!((c.point - expect).norm() < 1e-12);
    }

    #[test]
    fn measurement_derivatives_match_finite_differences() {
        for kind in [MeasKind::Pixel, MeasKind::Strip, MeasKind::Radial, MeasKind::Azimuthal] {
            let pl = tilted_plane(kind);
            let s0 = [13.0, 8.0, 0.12, -0.07];
            let eval = |s: &[f64; 4]| {
                let c = cross(&pl, s[0], s[1], 42.0, s[2], s[3]).unwrap();
                let mut h = [0.0; 2];
                let mut dh = [[0.0; 4]; 2];
                let n = measure(kind, &c, &mut h, &mut dh);
                (h, dh, n)
            };
            let (_, dh, n) = eval(&s0);
            for i in 0..4 {
                let eps = 1e-6;
                let mut sp = s0;
                sp[i] += eps;
                let mut sm = s0;
                sm[i] -= eps;
                let (hp, _, _) = eval(&sp);
                let (hm, _, _) = eval(&sm);
                for r in 0..n {
                    let fd = (hp[r] - hm[r]) / (2.0 * eps);
                    assert!((fd - dh[r][i]).abs() < 1e-7 * (1.0 + fd.abs()), "{kind:?} r{r} i{i}: {fd} vs {}", dh[r][i]);
                }
            }
        }
    }

    #[test]
    fn material_between_finds_tilted_planes() {
        // a plane tilted by 0.3 rad with |u| <= 20 reaches 20 sin(0.3) ~ 5.9 mm off its z
        let tilted = Plane::new(Vector3::new(0.0, 0.0, 100.0), nalgebra::Rotation3::from_euler_angles(0.0, 0.3, 0.0).into_inner(), None, [1.0, 1.0], 0.01, Bounds::Box { u: [-20.0, 20.0], v: [-5.0, 5.0] });
        assert!((tilted.z_extent() - 20.0 * 0.3f64.sin()).abs() < 1e-12);
        let flat = Plane::new(Vector3::new(0.0, 0.0, 50.0), Matrix3::identity(), None, [1.0, 1.0], 0.01, Bounds::None);
        let det = Detector::new(vec![tilted.clone(), flat], None);
        // a track crossing the tilted plane at u = 20 (z ~ 94.1) is found from z range [90, 95]
        let c = cross(&det.planes[0], 20.0 * 0.3f64.cos(), 0.0, 90.0, 0.0, 0.0).unwrap();
        assert!((c.point.z - (100.0 - 20.0 * 0.3f64.sin())).abs() < 1e-9);
        let found: Vec<usize> = det.material_between(90.0, 95.0).map(|(i, _)| i).collect();
        assert_eq!(found, vec![0]);
        let none: Vec<usize> = det.material_between(60.0, 80.0).map(|(i, _)| i).collect();
        assert!(none.is_empty());
    }

    #[test]
    fn polar_bounds_wrap() {
        let b = Bounds::Polar { r: [8.2, 42.0], phi: [std::f64::consts::FRAC_PI_2, 3.0 * std::f64::consts::FRAC_PI_2] };
        assert!(b.contains(-20.0, 0.0)); // phi = pi
        assert!(!b.contains(20.0, 0.0));
        assert!(!b.contains(-5.0, 0.0)); // r too small
    }
}
