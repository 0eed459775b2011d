//! The one latency recorder of the project: an HdrHistogram of
//! microseconds, summarised as [`pb::LatencySummary`] (p50 / p90 / p99 /
//! max in ms). The service's `GetStats`, the offline bench and the client's
//! demo and load test all report through it, so their quantiles agree.

use std::time::Duration;

use hdrhistogram::Histogram;

use crate::v1 as pb;

/// Highest latency tracked, µs (one hour); longer ones saturate.
const MAX_US: u64 = 3_600_000_000;

/// A latency histogram with three significant digits.
#[derive(Debug, Clone)]
pub struct Latencies {
    hist: Histogram<u64>,
    sum_us: u128,
}

impl Default for Latencies {
    fn default() -> Self {
        Self {
            hist: Histogram::new_with_bounds(1, MAX_US, 3).expect("static histogram bounds"),
            sum_us: 0,
        }
    }
}

impl Latencies {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn record(&mut self, d: Duration) {
        let v = u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
        self.hist.saturating_record(v);
        self.sum_us += u128::from(v);
    }

    /// Records a latency given in milliseconds (negative and NaN as 0).
    pub fn record_ms(&mut self, ms: f64) {
        self.record(Duration::from_secs_f64((ms.max(0.0) / 1e3).min(3600.0)));
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &Latencies) {
        self.hist
            .add(&other.hist)
            .expect("histograms with the same bounds");
        self.sum_us += other.sum_us;
    }

    pub fn count(&self) -> u64 {
        self.hist.len()
    }

    /// Sum of the recorded latencies, s.
    pub fn sum_seconds(&self) -> f64 {
        self.sum_us as f64 / 1e6
    }

    /// The latency at quantile `q` in [0, 1], ms (NaN when empty).
    pub fn quantile_ms(&self, q: f64) -> f64 {
        if self.hist.is_empty() {
            f64::NAN
        } else {
            self.hist.value_at_quantile(q) as f64 / 1e3
        }
    }

    /// Count of samples at or below `ms`.
    pub fn count_at_or_below_ms(&self, ms: f64) -> u64 {
        self.hist.count_between(0, (ms * 1e3) as u64)
    }

    /// p50 / p90 / p99 / max; all zero when empty (as on the wire).
    pub fn summary(&self) -> pb::LatencySummary {
        if self.hist.is_empty() {
            return pb::LatencySummary::default();
        }
        pb::LatencySummary {
            count: self.hist.len(),
            p50_ms: self.quantile_ms(0.50),
            p90_ms: self.quantile_ms(0.90),
            p99_ms: self.quantile_ms(0.99),
            max_ms: self.hist.max() as f64 / 1e3,
        }
    }
}

/// Quantiles of small counts (iterations per step), on the same kind of
/// histogram, exact below 2048.
#[derive(Debug, Clone)]
pub struct Counts(Histogram<u64>);

impl Default for Counts {
    fn default() -> Self {
        Self(Histogram::new(3).expect("static histogram precision"))
    }
}

impl Counts {
    pub fn record(&mut self, n: u64) {
        self.0.saturating_record(n);
    }

    /// The count at quantile `q` in [0, 1] (NaN when empty).
    pub fn quantile(&self, q: f64) -> f64 {
        if self.0.is_empty() {
            f64::NAN
        } else {
            self.0.value_at_quantile(q) as f64
        }
    }

    /// The largest count (NaN when empty).
    pub fn max(&self) -> f64 {
        if self.0.is_empty() {
            f64::NAN
        } else {
            self.0.max() as f64
        }
    }
}

/// `p50 1.2 ms, p99 3.4 ms, max 5.6 ms`.
pub fn brief(s: &pb::LatencySummary) -> String {
    format!(
        "p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        s.p50_ms, s.p99_ms, s.max_ms
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_a_uniform_set() {
        let mut l = Latencies::new();
        for ms in 1..=100 {
            l.record_ms(f64::from(ms));
        }
        let s = l.summary();
        assert_eq!(s.count, 100);
        // Three significant digits: within 0.1 %.
        for (got, want) in [
            (s.p50_ms, 50.0),
            (s.p90_ms, 90.0),
            (s.p99_ms, 99.0),
            (s.max_ms, 100.0),
        ] {
            assert!((got - want).abs() <= want * 1e-3, "{got} vs {want}");
        }
        assert_eq!(Latencies::new().summary(), pb::LatencySummary::default());
        assert!(Latencies::new().quantile_ms(0.5).is_nan());
        let mut c = Counts::default();
        for n in [1, 1, 2, 5] {
            c.record(n);
        }
        assert_eq!((c.quantile(0.5), c.max()), (1.0, 5.0));
    }
}
