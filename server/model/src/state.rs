//! State and control layout (docs/model.md section 2).

/// Number of states: `[x_r, y_r, θ_r, v_r, ω_r, φ, d, φ̇, ḋ]`.
pub const NX: usize = 9;
/// Number of controls: `[a_r, ξ_r]`.
pub const NU: usize = 2;

pub type State = [f64; NX];
pub type Control = [f64; NU];

/// Index of each state component.
pub mod ix {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const THETA: usize = 2;
    pub const V: usize = 3;
    pub const OMEGA: usize = 4;
    pub const PHI: usize = 5;
    pub const D: usize = 6;
    pub const PHI_DOT: usize = 7;
    pub const D_DOT: usize = 8;
}

/// Names of the state components, for messages and JSON.
pub const STATE_NAMES: [&str; NX] = [
    "x_r", "y_r", "theta_r", "v_r", "omega_r", "phi", "d", "phi_dot", "d_dot",
];
