//! kfalign core: Kalman-filter track fit with the global covariance matrix
//! (W. D. Hulsbergen, NIM A 600 (2009) 471) and the pieces of a closed-form
//! alignment built on it.
//!
//! - `geometry`: planes, frames, crossings; `measurement`: the measurement models
//!   (one trait, one implementation per type); `dual`: dual numbers for their derivatives
//! - `propagation`: transport (straight line, RK4 in a constant field), multiple scattering
//! - `kalman`: filter, smoother, global covariance, H C H^T
//! - `fit`: the track fit on a detector (seed, sites, linearisation, iterations)
//! - `alignment`: the rigid-body derivative, the normal equations (dense, block-sparse),
//!   their accumulation over tracks and vertices
//! - `scatterers`: the gradient of kinks that move with their sensors, and its marginal
//!   correction (theory section 8)
//! - `vertex`: vertex and mass constraints applied without refitting the tracks
//! - `sparse_solve`: sparse LDL^T (faer) of the bordered alignment system
//! - `selinv`: the diagonal blocks of its inverse by selected inversion (Takahashi)
//! - `batch`: the entry points the bindings call (batch fit, exports), returning plain
//!   structs; `python` (feature "python") only converts arguments and results

pub mod alignment;
pub mod batch;
pub mod dual;
pub mod fit;
pub mod geometry;
pub mod kalman;
pub mod measurement;
pub mod mille;
pub mod propagation;
pub mod scatterers;
pub mod selinv;
pub mod sparse_factor;
pub mod sparse_solve;
pub mod vertex;

#[cfg(test)]
mod props;

#[cfg(feature = "python")]
mod python;
