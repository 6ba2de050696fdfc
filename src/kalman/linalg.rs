//! Small fixed-size linear algebra for the hot loops, written out so that it
//! inlines and unrolls.

use super::{Matd, Vecd};
use nalgebra::SMatrix;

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

/// The mean of a matrix and its transpose, in place.
pub(super) fn symmetrise<const D: usize>(m: &mut Matd<D>) {
    for i in 0..D {
        for j in 0..i {
            let a = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = a;
            m[(j, i)] = a;
        }
    }
}

#[inline(always)]
pub(super) fn mirror_upper<const D: usize>(m: &mut Matd<D>) {
    for i in 0..D {
        for j in 0..i {
            m[(i, j)] = m[(j, i)];
        }
    }
}

