//! kfalign core: Kalman-filter track fit with the global covariance matrix
//! (W. D. Hulsbergen, NIM A 600 (2009) 471) and the pieces of a closed-form
//! alignment built on it.
//!
//! - `geometry`: planes, frames, measurement models
//! - `propagation`: transport (straight line, RK4 in a constant field), multiple scattering
//! - `kalman`: filter, smoother, global covariance, H C H^T
//! - `fit`: the track fit on a detector (seeding, material, iterations)
//! - `derivative`: the rigid-body alignment derivative of a measurement and of its crossing
//! - `alignment`: the accumulation of the normal equations
//! - `scatterers`: the gradient of kinks that move with their sensors, and its marginal
//!   correction (theory section 8)
//! - `vertex`: vertex and mass constraints applied without refitting the tracks
//! - `sparse_solve`: sparse LDL^T (faer) of the bordered alignment system
//! - `selinv`: the diagonal blocks of its inverse by selected inversion (Takahashi)

pub mod alignment;
pub mod derivative;
pub mod fit;
pub mod geometry;
pub mod kalman;
pub mod propagation;
pub mod scatterers;
pub mod selinv;
pub mod sparse_solve;
pub mod vertex;

#[cfg(feature = "python")]
mod python;
