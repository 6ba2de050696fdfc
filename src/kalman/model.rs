//! The linear(ised) model of one track: measurement rows per site and the
//! transports between sites.

use super::{straight_q, TrackClass};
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
    /// which smoother fits the chain (`smooth`): the builder's word, set once per
    /// track (`TrackClass::Split` says the chain falls apart into projections)
    pub class: TrackClass,
    /// the builder's word that every F has the form of a transport in a homogeneous
    /// field (D = 5): the position columns are the identity's and q/p is carried (row 4
    /// is e4), so only rows x, y, tx, ty of the columns tx, ty, q/p move; the products
    /// with F then use that block alone
    pub f_block: bool,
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
            class: TrackClass::General,
            f_block: false,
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
        self.class = TrackClass::General;
        self.f_block = false;
    }

    /// F_s M (M square), using the straight-line form where known.
    #[inline]
    pub(super) fn f_times(&self, s: usize, m: &Matd<D>) -> Matd<D> {
        let dz = self.straight_dz.get(s).copied().unwrap_or(f64::NAN);
        if dz.is_nan() {
            if self.f_block && D == 5 {
                // F = I + N, N in rows 0..4 of the columns 2..5
                let f = &self.f[s];
                let mut o = *m;
                for c in 0..D {
                    let (m2, m3, m4) = (m[(2, c)], m[(3, c)], m[(4, c)]);
                    for r in 0..4 {
                        let n2 = if r == 2 { f[(r, 2)] - 1.0 } else { f[(r, 2)] };
                        let n3 = if r == 3 { f[(r, 3)] - 1.0 } else { f[(r, 3)] };
                        o[(r, c)] += n2 * m2 + n3 * m3 + f[(r, 4)] * m4;
                    }
                }
                return o;
            }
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
    pub(super) fn f_c_ft(&self, s: usize, c: &Matd<D>) -> Matd<D> {
        let dz = self.straight_dz.get(s).copied().unwrap_or(f64::NAN);
        if dz.is_nan() {
            if self.f_block && D == 5 {
                // (F C) F^T = F C + (F C) N^T, N as in f_times
                let f = &self.f[s];
                let mut o = self.f_times(s, c);
                for r in 0..D {
                    let (o2, o3, o4) = (o[(r, 2)], o[(r, 3)], o[(r, 4)]);
                    for q in 0..4 {
                        let n2 = if q == 2 { f[(q, 2)] - 1.0 } else { f[(q, 2)] };
                        let n3 = if q == 3 { f[(q, 3)] - 1.0 } else { f[(q, 3)] };
                        o[(r, q)] += o2 * n2 + o3 * n3 + o4 * f[(q, 4)];
                    }
                }
                return o;
            }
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
