//! The *observe* stage: from the measured state to the state a plan starts
//! from. It keeps the commands in flight and the online estimators (the
//! actuation delay, `mpc.estimate_delay`; the floor friction,
//! [`crate::config::AdaptationSettings`]), predicts the state over the
//! delay, when this step's command takes effect, and clamps it into the
//! OCP's bounds.

use std::collections::VecDeque;

use freepush_model::state::{ix, STATE_NAMES};
use freepush_model::{Model, State};

use super::output::{Adjustment, Command};
use crate::adapt::{FrictionEstimator, FrictionTuning};
use crate::config::{Config, MAX_DELAY_PERIODS};
use crate::delay::{DelayEstimator, DelayTuning};
use crate::ocp::x_index;

/// What the controller has observed and sent.
#[derive(Debug)]
pub(super) struct Observer {
    /// The configured delay, `mpc.delay_periods` (the estimate's prior).
    prior_delay: usize,
    delay_tuning: DelayTuning,
    dt: f64,
    substeps: usize,
    /// The commands of the last [`MAX_DELAY_PERIODS`] steps, oldest first:
    /// the last `delay` of them are still to be applied when the next
    /// observation arrives.
    in_flight: VecDeque<Command>,
    /// The online delay estimate, with `mpc.estimate_delay`.
    delay_estimator: Option<DelayEstimator>,
    /// Online friction adaptation, when on.
    friction: Option<FrictionEstimator>,
}

impl Observer {
    pub(super) fn new(
        config: &Config,
        delay_tuning: DelayTuning,
        friction_tuning: FrictionTuning,
    ) -> Self {
        let friction = config.adaptation.enabled.then(|| {
            FrictionEstimator::new(
                config.adaptation,
                friction_tuning,
                &config.model(),
                config.mpc.dt,
                config.mpc.substeps,
            )
        });
        Self {
            prior_delay: config.mpc.delay_periods,
            delay_tuning,
            dt: config.mpc.dt,
            substeps: config.mpc.substeps,
            in_flight: VecDeque::new(),
            delay_estimator: config
                .mpc
                .estimate_delay
                .then(|| DelayEstimator::new(config.mpc.delay_periods, delay_tuning)),
            friction,
        }
    }

    /// Forgets the commands in flight, the delay estimate and the friction
    /// estimate (the next run may be another robot and another box).
    pub(super) fn reset(&mut self) {
        self.in_flight.clear();
        if let Some(e) = &mut self.delay_estimator {
            *e = DelayEstimator::new(self.prior_delay, self.delay_tuning);
        }
        if let Some(f) = &mut self.friction {
            f.reset();
        }
    }

    /// The robot velocity a step's observation reports, for the delay
    /// estimate (before the step plans).
    pub(super) fn observe_delay(&mut self, state: &State) {
        if let Some(e) = &mut self.delay_estimator {
            e.observe(state[ix::V], state[ix::OMEGA]);
        }
    }

    /// The friction estimator's observation of the measured `state` (one
    /// period after the last step's): its estimate, to plan with; `None`
    /// when adaptation is off.
    pub(super) fn adapt(&mut self, state: &State) -> Option<f64> {
        Some(self.friction.as_mut()?.observe(state).mu)
    }

    /// The current friction estimate, when adaptation is on.
    pub(super) fn friction_mu(&self) -> Option<f64> {
        self.friction.as_ref().map(FrictionEstimator::mu)
    }

    /// The actuation delay planned for, periods: the estimate, or the
    /// configured `mpc.delay_periods`.
    pub(super) fn delay_periods(&self) -> usize {
        self.delay_estimator
            .as_ref()
            .map_or(self.prior_delay, DelayEstimator::delay)
    }

    /// Records `command` as sent.
    pub(super) fn sent(&mut self, command: Command) {
        if let Some(e) = &mut self.delay_estimator {
            e.sent(command.v, command.omega);
        }
        self.in_flight.push_back(command);
        while self.in_flight.len() > MAX_DELAY_PERIODS {
            self.in_flight.pop_front();
        }
    }

    /// The caller's record of the commands sent for the last periods.
    pub(super) fn set_in_flight(&mut self, commands: &[Command]) {
        let recent = &commands[commands.len().saturating_sub(MAX_DELAY_PERIODS)..];
        self.in_flight.clear();
        self.in_flight.extend(recent.iter().copied());
        if let Some(e) = &mut self.delay_estimator {
            e.correct_recent(recent.iter().map(|c| [c.v, c.omega]));
        }
    }

    /// Periods went by unseen: the delay estimate's record starts again.
    pub(super) fn forget_delay_history(&mut self) {
        if let Some(e) = &mut self.delay_estimator {
            e.reset();
        }
    }

    #[cfg(test)]
    pub(super) fn last_sent(&self) -> Option<&Command> {
        self.in_flight.back()
    }

    #[cfg(test)]
    pub(super) fn in_flight_is_empty(&self) -> bool {
        self.in_flight.is_empty()
    }

    /// The state [`Observer::delay_periods`] periods after the measured
    /// `state`, when the command of this step will take effect: `model`
    /// rolled on under the commands in flight (a period whose command is
    /// not known, before the first, holds the measured velocity, as a
    /// robot's velocity loop does until a command arrives).
    pub(super) fn predict(&self, model: &Model, state: &State) -> State {
        let k = self.delay_periods();
        let known = k.min(self.in_flight.len());
        let mut x = *state;
        let held = Command {
            v: state[ix::V],
            omega: state[ix::OMEGA],
        };
        let in_flight = self
            .in_flight
            .range(self.in_flight.len() - known..)
            .copied();
        for c in std::iter::repeat_n(held, k - known).chain(in_flight) {
            x = model.track_velocity(&x, c.v, c.omega, self.dt, self.substeps);
        }
        x
    }
}

/// Clamps a state into the OCP's variable bounds `(lower, upper)` (those of
/// the first planned state), reporting each component moved.
pub(super) fn clamp(bounds: (&[f64], &[f64]), state: &State) -> (State, Vec<Adjustment>) {
    let (lower, upper) = bounds;
    let x1 = x_index(1);
    let mut x = *state;
    let mut adjustments = Vec::new();
    for i in [ix::V, ix::OMEGA, ix::PHI, ix::D] {
        let used = x[i].clamp(lower[x1 + i], upper[x1 + i]);
        if used != x[i] {
            adjustments.push(Adjustment {
                field: STATE_NAMES[i],
                measured: x[i],
                used,
            });
            x[i] = used;
        }
    }
    (x, adjustments)
}

#[cfg(test)]
mod tests {
    use super::*;
    use freepush_model::NX;

    #[test]
    fn a_delayed_robot_is_predicted_from_the_commands_in_flight() {
        let mut config = Config::default();
        config.mpc.delay_periods = 1;
        config.mpc.estimate_delay = false;
        let model = config.model();
        let (dt, substeps) = (config.mpc.dt, config.mpc.substeps);
        let mut o = Observer::new(&config, DelayTuning::default(), FrictionTuning::default());
        let mut state: State = [0.0; NX];
        state[ix::V] = 0.2;
        state[ix::OMEGA] = -0.1;
        // Before any command: the robot's velocity loop holds its velocity.
        let held = model.track_velocity(&state, 0.2, -0.1, dt, substeps);
        assert_eq!(o.predict(&model, &state), held);
        // Only the last `delay_periods` commands are still in flight.
        let older = Command { v: 0.3, omega: 0.5 };
        let last = Command { v: 0.1, omega: 0.3 };
        o.set_in_flight(&[older, last]);
        assert_eq!(
            o.predict(&model, &state),
            model.track_velocity(&state, last.v, last.omega, dt, substeps)
        );
        // Without a delay the measured state is planned from as it is.
        config.mpc.delay_periods = 0;
        let mut none = Observer::new(&config, DelayTuning::default(), FrictionTuning::default());
        none.set_in_flight(&[last]);
        assert_eq!(none.predict(&model, &state), state);
    }

    #[test]
    fn only_what_is_outside_the_bounds_is_moved_and_reported() {
        let lower = vec![-1.0; x_index(1) + NX];
        let upper = vec![1.0; x_index(1) + NX];
        let mut state: State = [0.0; NX];
        state[ix::X] = 5.0; // positions are not bounded here
        state[ix::V] = 1.5;
        state[ix::D] = -0.5;
        let (x, adjustments) = clamp((&lower, &upper), &state);
        assert_eq!(x[ix::X], 5.0);
        assert_eq!(x[ix::V], 1.0);
        assert_eq!(x[ix::D], -0.5);
        assert_eq!(
            adjustments,
            vec![Adjustment {
                field: STATE_NAMES[ix::V],
                measured: 1.5,
                used: 1.0
            }]
        );
    }
}
