//! The freepush server library: the free-pushing OCP for Ipopt, the
//! warm-started controller, the closed-loop runs used by tests, benchmarks
//! and the demo, the offline command line and the gRPC service. Settings
//! come from `freepush-config`, plants from `freepush-plant`.

pub use freepush_config as config;
pub mod adapt;
pub mod controller;
pub mod delay;
pub mod error;
pub mod ocp;
pub mod sim;
pub mod template;

pub use config::{Config, HessianStrategy, MpcSettings};
pub use controller::{Command, CommandSource, Controller, ControllerError, Plan, StepOutput};
pub use freepush_ipopt::Status;
pub mod cli;
pub mod service;
