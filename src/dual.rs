//! Forward-mode dual numbers: a value and its derivatives along N directions, and
//! the scalar interface (`Sc`) that lets one formula serve f64 and its derivative
//! (the measurement models, the alignment derivative).

use std::ops::{Add, Div, Mul, Neg, Sub};

/// The arithmetic the measurement models and the derivative need.
pub trait Sc: Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + Neg<Output = Self> + Mul<f64, Output = Self> + Add<f64, Output = Self> {
    fn c(v: f64) -> Self;
    fn val(self) -> f64;
    fn sqrt(self) -> Self;
}

impl Sc for f64 {
    #[inline(always)]
    fn c(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn val(self) -> f64 {
        self
    }
    #[inline(always)]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
}

/// A value and its derivatives along N directions (forward-mode differentiation; the
/// marginal gradient takes one direction per measured coordinate of a site).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual<const N: usize> {
    pub v: f64,
    pub d: [f64; N],
}

impl<const N: usize> Default for Dual<N> {
    fn default() -> Self {
        Dual { v: 0.0, d: [0.0; N] }
    }
}

impl<const N: usize> Add for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn add(self, o: Dual<N>) -> Dual<N> {
        Dual { v: self.v + o.v, d: std::array::from_fn(|i| self.d[i] + o.d[i]) }
    }
}
impl<const N: usize> Add<f64> for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn add(self, o: f64) -> Dual<N> {
        Dual { v: self.v + o, d: self.d }
    }
}
impl<const N: usize> Sub for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn sub(self, o: Dual<N>) -> Dual<N> {
        Dual { v: self.v - o.v, d: std::array::from_fn(|i| self.d[i] - o.d[i]) }
    }
}
impl<const N: usize> Mul for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn mul(self, o: Dual<N>) -> Dual<N> {
        Dual { v: self.v * o.v, d: std::array::from_fn(|i| self.d[i] * o.v + self.v * o.d[i]) }
    }
}
impl<const N: usize> Mul<f64> for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn mul(self, o: f64) -> Dual<N> {
        Dual { v: self.v * o, d: std::array::from_fn(|i| self.d[i] * o) }
    }
}
impl<const N: usize> Div for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn div(self, o: Dual<N>) -> Dual<N> {
        let q = self.v / o.v;
        let r = 1.0 / o.v;
        Dual { v: q, d: std::array::from_fn(|i| (self.d[i] - q * o.d[i]) * r) }
    }
}
impl<const N: usize> Neg for Dual<N> {
    type Output = Dual<N>;
    #[inline(always)]
    fn neg(self) -> Dual<N> {
        Dual { v: -self.v, d: std::array::from_fn(|i| -self.d[i]) }
    }
}
impl<const N: usize> Sc for Dual<N> {
    #[inline(always)]
    fn c(v: f64) -> Dual<N> {
        Dual { v, d: [0.0; N] }
    }
    #[inline(always)]
    fn val(self) -> f64 {
        self.v
    }
    #[inline(always)]
    fn sqrt(self) -> Dual<N> {
        let r = self.v.sqrt();
        let h = 0.5 / r;
        Dual { v: r, d: std::array::from_fn(|i| self.d[i] * h) }
    }
}

