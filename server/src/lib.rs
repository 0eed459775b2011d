//! The freepush server library: MPC settings, the free-pushing OCP for
//! Ipopt, the warm-started controller, and the closed-loop simulation used
//! by tests, benchmarks and the demo.

pub mod config;
pub mod controller;
pub mod ocp;
pub mod sim;

pub use config::{Config, HessianStrategy, MpcSettings};
pub use controller::{Command, CommandSource, Controller, ControllerError, Plan, StepOutput};
pub use freepush_ipopt::Status;
pub mod cli;
pub mod service;
