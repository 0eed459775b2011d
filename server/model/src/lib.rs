//! The free-pushing contact model of Tang, Wisse & Pan (RA-L 2024) as
//! specified in docs/model.md: robot and object parameters, the dynamics in
//! generalized coordinates, the independent DAE form used to check them,
//! integrators, exact derivatives, and conversion from measured poses.
//!
//! This crate knows nothing of any solver or transport; it is shared by the
//! server (OCP, plant simulator) and the client (embedded plant).

pub mod adjoint;
pub mod contact;
pub mod dae;
pub mod dynamics;
pub mod integrate;
pub mod params;
pub mod scalar;
pub mod sens;
pub mod simd;
pub mod state;

pub use contact::{ContactEstimate, Observation};
pub use dynamics::{Model, Pose};
pub use params::{FrictionModel, ObjectParams, ParamError, RobotParams};
pub use scalar::{Dual, Scalar};
pub use state::{Control, State, NU, NX};

#[cfg(test)]
mod tests;
