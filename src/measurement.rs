//! The contract's measurement types. Each is a model of what a sensor measures at
//! the local crossing point (u, v) of a track: its dimension and the measured
//! values h(u, v) with their gradient dh/d(u, v). The chain rule to the track state
//! (`geometry::measure`) and to the alignment parameters (`alignment::derivative`)
//! is written once, over these models, in any scalar type (f64 or dual numbers).
//!
//! A new measurement type: a struct implementing `MeasurementModel` below, and one
//! line in `kinds!` (its variant, contract name and code). Python reads the names
//! and dimensions from `_core.MEASUREMENT_KINDS` / `MEASUREMENT_DIMS`.

use crate::dual::Sc;

/// What a sensor measures at the local crossing (u, v).
pub trait MeasurementModel {
    /// the number of measured coordinates (1 or 2)
    const DIM: usize;
    /// h(u, v) and the rows of dh/d(u, v) (the first DIM are used)
    fn measure<T: Sc>(u: T, v: T) -> ([T; 2], [[T; 2]; 2]);
}

/// Both local coordinates.
pub struct Pixel;
/// The local u (a strip along v).
pub struct Strip;
/// The radius r = |(u, v)| (an R sensor of circular strips).
pub struct Radial;
/// The azimuth phi = atan2(v, u) (a phi sensor of radial strips).
pub struct Azimuthal;

impl MeasurementModel for Pixel {
    const DIM: usize = 2;
    #[inline(always)]
    fn measure<T: Sc>(u: T, v: T) -> ([T; 2], [[T; 2]; 2]) {
        let (one, zero) = (T::c(1.0), T::c(0.0));
        ([u, v], [[one, zero], [zero, one]])
    }
}

impl MeasurementModel for Strip {
    const DIM: usize = 1;
    #[inline(always)]
    fn measure<T: Sc>(u: T, _v: T) -> ([T; 2], [[T; 2]; 2]) {
        let (one, zero) = (T::c(1.0), T::c(0.0));
        ([u, zero], [[one, zero], [zero, zero]])
    }
}

impl MeasurementModel for Radial {
    const DIM: usize = 1;
    #[inline(always)]
    fn measure<T: Sc>(u: T, v: T) -> ([T; 2], [[T; 2]; 2]) {
        let zero = T::c(0.0);
        let r2 = u * u + v * v;
        // at the centre the gradient is undefined: a tiny radius keeps it finite
        let r = if r2.val() > 1e-24 { r2.sqrt() } else { T::c(1e-12) };
        ([r, zero], [[u / r, v / r], [zero, zero]])
    }
}

impl MeasurementModel for Azimuthal {
    const DIM: usize = 1;
    #[inline(always)]
    fn measure<T: Sc>(u: T, v: T) -> ([T; 2], [[T; 2]; 2]) {
        let zero = T::c(0.0);
        let r2 = u * u + v * v;
        let r2 = if r2.val() > 1e-24 { r2 } else { T::c(1e-24) };
        // the value only in f64: phi itself never needs a dual part here
        ([T::c(v.val().atan2(u.val())), zero], [[-v / r2, u / r2], [zero, zero]])
    }
}

/// The measurement kinds: the enum, the contract's names and codes, and the dispatch
/// to the models, from one list.
macro_rules! kinds {
    ($(($variant:ident, $name:literal, $code:literal)),* $(,)?) => {
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        pub enum MeasKind {
            $($variant),*
        }

        impl MeasKind {
            /// The contract's names, by code.
            pub const NAMES: [&'static str; [$($code),*].len()] = [$($name),*];
            /// The dimensions, by code.
            pub const DIMS: [usize; [$($code),*].len()] = [$(<$variant as MeasurementModel>::DIM),*];

            /// Some(None): a pure scatterer (code -1); None: an unknown code.
            pub fn from_code(code: i32) -> Option<Option<MeasKind>> {
                match code {
                    -1 => Some(None),
                    $($code => Some(Some(MeasKind::$variant)),)*
                    _ => None,
                }
            }

            /// The number of measured coordinates.
            pub fn dim(self) -> usize {
                match self {
                    $(MeasKind::$variant => <$variant as MeasurementModel>::DIM),*
                }
            }

            /// (dimension, h(u, v), dh/d(u, v)) of this kind's model.
            #[inline(always)]
            pub fn measure<T: Sc>(self, u: T, v: T) -> (usize, [T; 2], [[T; 2]; 2]) {
                match self {
                    $(MeasKind::$variant => {
                        let (h, g) = <$variant as MeasurementModel>::measure(u, v);
                        (<$variant as MeasurementModel>::DIM, h, g)
                    })*
                }
            }
        }
    };
}

kinds!((Pixel, "pixel", 0), (Strip, "strip", 1), (Radial, "radial", 2), (Azimuthal, "azimuthal", 3));
