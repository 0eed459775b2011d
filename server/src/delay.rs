//! Online estimation of the robot stack's actuation delay (in control
//! periods) from the robot velocities it reports against the commands sent.
//!
//! The robot's velocity loop reaches a command by the end of the period in
//! which it is applied (docs/model.md section 5), so the velocity measured with
//! observation `k` is the command applied during the period before it:
//! `c[k-1-L]` for a delay of `L` periods. Over a sliding window the
//! estimator scores each `L` in `[0, MAX_DELAY_PERIODS]` by the squared
//! difference of the measured velocities and the commands `L` periods
//! older (ω weighted by a length, so both are speeds), and moves to the
//! best-scoring `L` only when it explains the window clearly better than
//! the current one: while commands hardly change, every delay fits alike
//! and the estimate stays where it is. Until the window has filled, the
//! scores run over the periods there are (at least [`DelayTuning::min_scored`]), with
//! the delays that so many periods can tell apart: a delivery's first
//! seconds, its turn on the spot, are the ones a wrong delay costs most.
//!
//! It assumes one observation per control period, as the controller's
//! prediction does; where periods went by unseen (a service that answered
//! or dropped some observations itself) its record starts again
//! ([`DelayEstimator::reset`]). This module knows nothing of the solver or
//! the service.

use std::collections::VecDeque;

use crate::config::MAX_DELAY_PERIODS;

/// The estimator's tuning (part of the controller's,
/// [`crate::controller::ControllerTuning`]; not a user setting).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DelayTuning {
    /// Periods of measurements scored. Default 30.
    pub window: usize,
    /// Fewest periods a score runs over, before the window has filled.
    /// Default 5.
    pub min_scored: usize,
    /// A delay is taken up when its score is below this fraction of the
    /// current one's... Default 0.5.
    pub switch_ratio: f64,
    /// ...and better by at least this much per scored period, (m/s)²: the
    /// velocity loop's own error does not move the estimate. Default 1e-4.
    pub switch_margin: f64,
    /// Length that turns a turn-rate error into a speed, m (about the
    /// robot's radius: the speed of its rim). Default 0.3.
    pub omega_length: f64,
}

impl Default for DelayTuning {
    fn default() -> Self {
        Self {
            window: 30,
            min_scored: 5,
            switch_ratio: 0.5,
            switch_margin: 1e-4,
            omega_length: 0.3,
        }
    }
}

impl DelayTuning {
    pub fn validate(&self) -> Result<(), freepush_model::ParamError> {
        use freepush_model::params::check_range;
        let count = |field: &str, v: usize, lo: usize, hi: usize| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(freepush_model::ParamError::new(
                    field,
                    format!("must be in [{lo}, {hi}], got {v}"),
                ))
            }
        };
        count("tuning.delay.window", self.window, 2, 1000)?;
        count("tuning.delay.min_scored", self.min_scored, 1, self.window)?;
        check_range("tuning.delay.switch_ratio", self.switch_ratio, 0.0, 1.0)?;
        check_range("tuning.delay.switch_margin", self.switch_margin, 0.0, 1.0)?;
        check_range("tuning.delay.omega_length", self.omega_length, 0.0, 10.0)
    }
}

/// The delay estimate and what it is made from.
#[derive(Debug, Clone)]
pub struct DelayEstimator {
    tuning: DelayTuning,
    delay: usize,
    /// Commands sent, oldest first; the last is the latest step's.
    commands: VecDeque<[f64; 2]>,
    /// Measured `(v, ω)`, oldest first; `measured[i]` came with the
    /// observation after `commands[i + offset]` was sent (see `observe`).
    measured: VecDeque<[f64; 2]>,
}

impl DelayEstimator {
    /// Starts at `prior` periods.
    pub fn new(prior: usize, tuning: DelayTuning) -> Self {
        Self {
            tuning,
            delay: prior.min(MAX_DELAY_PERIODS),
            commands: VecDeque::with_capacity(tuning.window + MAX_DELAY_PERIODS + 2),
            measured: VecDeque::with_capacity(tuning.window + 1),
        }
    }

    /// The current estimate, periods.
    pub fn delay(&self) -> usize {
        self.delay
    }

    /// Forgets the history (a new robot or a gap), keeping the estimate.
    pub fn reset(&mut self) {
        self.commands.clear();
        self.measured.clear();
    }

    /// The robot velocity `(v, ω)` of a new observation, before this
    /// step's command is sent; updates the estimate.
    pub fn observe(&mut self, v: f64, omega: f64) {
        if self.commands.is_empty() {
            return; // nothing sent yet to compare with
        }
        self.measured.push_back([v, omega]);
        if self.measured.len() > self.tuning.window {
            self.measured.pop_front();
        }
        self.update();
    }

    /// Records the command sent for the step just made.
    pub fn sent(&mut self, v: f64, omega: f64) {
        self.commands.push_back([v, omega]);
        if self.commands.len() > self.tuning.window + MAX_DELAY_PERIODS + 1 {
            self.commands.pop_front();
        }
    }

    /// Replaces the latest commands with what the caller says was sent
    /// (oldest first; a session's stops, which the controller never made).
    pub fn correct_recent(&mut self, sent: impl ExactSizeIterator<Item = [f64; 2]>) {
        let n = sent.len().min(self.commands.len());
        let (skip, start) = (sent.len() - n, self.commands.len() - n);
        for (slot, c) in self.commands.range_mut(start..).zip(sent.skip(skip)) {
            *slot = c;
        }
    }

    /// Score of delay `lag` over the latest `n` periods: the mean squared
    /// speed difference.
    fn score(&self, lag: usize, n: usize) -> f64 {
        // measured.back() came after commands.back() was sent: it is the
        // velocity of the period in which commands[len - 1 - lag] applied.
        let m = self.measured.len();
        let c = self.commands.len();
        let sum: f64 = (0..n)
            .map(|i| {
                let meas = self.measured[m - 1 - i];
                let cmd = self.commands[c - 1 - lag - i];
                let dv = meas[0] - cmd[0];
                let dw = (meas[1] - cmd[1]) * self.tuning.omega_length;
                dv * dv + dw * dw
            })
            .sum();
        sum / n as f64
    }

    fn update(&mut self) {
        // The delays the history can score over at least `min_scored`
        // periods, all over the same periods: the window once it has
        // filled (and the commands reach back far enough for every delay).
        let (m, c) = (self.measured.len(), self.commands.len());
        let min_scored = self.tuning.min_scored;
        let Some(longest) = c.checked_sub(min_scored) else {
            return;
        };
        let highest = MAX_DELAY_PERIODS.min(longest);
        let n = m.min(c - highest);
        if n < min_scored || self.delay > highest {
            return;
        }
        let current = self.score(self.delay, n);
        let best = (0..=highest)
            .map(|lag| (lag, self.score(lag, n)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((lag, s)) = best {
            if s < self.tuning.switch_ratio * current && current - s > self.tuning.switch_margin {
                self.delay = lag;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default tuning's window and shortest score.
    const WINDOW: usize = 30;
    const MIN_SCORED: usize = 5;

    /// A robot that applies each command `delay` periods late, its
    /// velocity reaching the applied command by the period's end; the
    /// commands sweep so that every delay is distinguishable.
    fn drive(est: &mut DelayEstimator, delay: usize, steps: usize) {
        let command = |k: usize| {
            [
                0.15 + 0.1 * (k as f64 * 0.4).sin(),
                0.4 * (k as f64 * 0.3).cos(),
            ]
        };
        for k in 0..steps {
            // The velocity observed at step k: the command of step k-1-delay
            // (rest before the first arrives).
            let applied = k.checked_sub(1 + delay).map_or([0.0, 0.0], command);
            est.observe(applied[0], applied[1]);
            let c = command(k);
            est.sent(c[0], c[1]);
        }
    }

    #[test]
    fn the_delay_that_explains_the_velocities_is_found() {
        for truth in 0..=3 {
            for prior in [0, 1, 4] {
                let mut est = DelayEstimator::new(prior, DelayTuning::default());
                drive(&mut est, truth, WINDOW + 20);
                assert_eq!(est.delay(), truth, "truth {truth}, prior {prior}");
            }
        }
    }

    #[test]
    fn the_delay_is_found_before_the_window_has_filled() {
        // A delivery's first second: MIN_SCORED periods to score over, and
        // enough commands behind them for the delays to be told apart.
        for truth in 0..=3 {
            for prior in [0, 1] {
                let mut est = DelayEstimator::new(prior, DelayTuning::default());
                drive(&mut est, truth, MIN_SCORED + truth + 3);
                assert_eq!(est.delay(), truth, "truth {truth}, prior {prior}");
            }
        }
    }

    #[test]
    fn too_short_a_history_leaves_the_prior() {
        let mut est = DelayEstimator::new(0, DelayTuning::default());
        drive(&mut est, 2, MIN_SCORED);
        assert_eq!(est.delay(), 0);
    }

    #[test]
    fn steady_commands_leave_the_estimate_where_it_is() {
        let mut est = DelayEstimator::new(1, DelayTuning::default());
        for _ in 0..3 * WINDOW {
            est.observe(0.2, 0.1);
            est.sent(0.2, 0.1);
        }
        assert_eq!(est.delay(), 1);
    }

    #[test]
    fn corrected_commands_replace_the_latest() {
        let mut est = DelayEstimator::new(0, DelayTuning::default());
        est.sent(0.1, 0.0);
        est.sent(0.2, 0.0);
        est.sent(0.3, 0.0);
        est.correct_recent([[0.0, 0.0], [0.0, 0.5]].into_iter());
        let got: Vec<_> = est.commands.iter().copied().collect();
        assert_eq!(got, [[0.1, 0.0], [0.0, 0.0], [0.0, 0.5]]);
    }
}
