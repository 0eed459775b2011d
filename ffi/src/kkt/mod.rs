//! The `structured` linear solver: our own sparse symmetric indefinite LDLᵀ, handed to Ipopt
//! through its MA27 interface ([`LinearSolver::Structured`](crate::LinearSolver::Structured)).
//!
//! Debian's Ipopt 3.11 loads HSL's MA27 at run time, unless a program has registered its own
//! four routines with `LSL_setMA27` (`HSLLoader.h`); `linear_solver ma27` then calls them.
//! [`register`] does that once per process, before the first solve that asks for it. The
//! routines keep MA27's contract as Ipopt's `Ma27TSolverInterface` relies on it (1-based
//! triplets from either triangle, duplicates summed; `INFO(15)` the number of negative
//! eigenvalues; `CNTL(1)` the pivot tolerance; `INFO(1)` = −3/−4 to ask for more workspace,
//! −5 for a singular matrix; the factor kept in Ipopt's own `A` and `IW` arrays between the
//! factorisation and the solves), see `ma27.rs`.
//!
//! Inside, a frontal LDLᵀ (`frontal.rs`) on an order that follows the matrix's band
//! (`analysis.rs`). Ipopt asks for a new analysis at every `OptimizeTNLP` and
//! `ReOptimizeTNLP`, though the pattern of a configuration never changes: analyses are cached
//! here by pattern, so each pattern is analysed once per process.

mod analysis;
mod frontal;
mod ma27;
mod solve;

pub use analysis::PatternError;
pub use frontal::{Outcome, PivotSettings};

use std::sync::{Mutex, MutexGuard, Once};

use analysis::Analysis;
use frontal::Workspace;

/// Whether the factorisation runs its AVX2 copy: the CPU has AVX2.
#[inline(always)]
fn use_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Patterns whose analysis is kept (least recently used dropped first). A solver worker serves
/// one pattern per configuration in use; the analysis of a dropped one is simply redone.
pub const CACHED_PATTERNS: usize = 16;

/// A symmetric matrix as triplets (0-based; either triangle; duplicates are summed).
#[derive(Debug, Clone, PartialEq)]
pub struct SymmetricTriplets {
    pub n: usize,
    pub rows: Vec<usize>,
    pub cols: Vec<usize>,
    pub values: Vec<f64>,
}

/// A KKT matrix Ipopt factored, with what the factorisation said ([`record`]).
#[derive(Debug, Clone)]
pub struct Recorded {
    pub matrix: SymmetricTriplets,
    pub settings: PivotSettings,
    pub outcome: Outcome,
}

/// A factor of a [`SymmetricTriplets`] matrix ([`factorize`]).
#[derive(Debug, Clone)]
pub struct Factor {
    ints: Vec<i32>,
    reals: Vec<f64>,
    /// Negative eigenvalues of the matrix (its inertia, with the zero count 0).
    pub negative_eigenvalues: usize,
    /// Largest dense front of the factorisation.
    pub max_front: usize,
}

impl Factor {
    /// Overwrites `rhs` (length n) with the solution of `A x = rhs`.
    pub fn solve(&self, rhs: &mut [f64]) {
        solve::solve(&self.ints, &self.reals, rhs).expect("a factor of this size");
    }
}

/// Factors `m` as Ipopt's calls would: `Ok(None)` when the matrix is singular.
pub fn factorize(
    m: &SymmetricTriplets,
    settings: &PivotSettings,
) -> Result<Option<Factor>, PatternError> {
    if m.rows.len() != m.cols.len() || m.rows.len() != m.values.len() {
        return Err(PatternError::BadSize);
    }
    let one_based = |v: &[usize]| -> Vec<i32> {
        v.iter()
            .map(|&i| i32::try_from(i + 1).unwrap_or(-1))
            .collect()
    };
    let an = Analysis::new(m.n, &one_based(&m.rows), &one_based(&m.cols))?;
    let mut ws = Workspace::new();
    Ok(match ws.factor(&an, &m.values, settings) {
        Outcome::Singular { .. } => None,
        Outcome::Factored {
            negative_eigenvalues,
        } => Some(Factor {
            ints: std::mem::take(&mut ws.ints),
            reals: std::mem::take(&mut ws.reals),
            negative_eigenvalues,
            max_front: ws.max_front,
        }),
    })
}

/// Registers the `structured` solver as Ipopt's MA27, once per process.
pub fn register() {
    static REGISTERED: Once = Once::new();
    REGISTERED.call_once(ma27::register);
}

/// From now on, keeps a copy of each matrix the `structured` solver factors for Ipopt, up to
/// `limit` of them (for tests and diagnostics; costs a copy per factorisation while on).
pub fn record(limit: usize) {
    let mut state = state();
    state.recording = Some(Recording {
        limit,
        kept: Vec::new(),
    });
}

/// Stops recording and returns what was kept.
pub fn take_recorded() -> Vec<Recorded> {
    state().recording.take().map(|r| r.kept).unwrap_or_default()
}

struct Recording {
    limit: usize,
    kept: Vec<Recorded>,
}

/// Process-wide: the cached analyses, the workspace and the recorder. Ipopt solves run one
/// at a time per process (crate docs), so the lock is never contended.
struct State {
    /// Most recently used last.
    analyses: Vec<Analysis>,
    workspace: Workspace,
    recording: Option<Recording>,
}

static STATE: Mutex<State> = Mutex::new(State {
    analyses: Vec::new(),
    workspace: Workspace::new(),
    recording: None,
});

fn state() -> MutexGuard<'static, State> {
    // A panic while holding the lock leaves at worst a half-written workspace or cache entry;
    // the workspace is reset by every factorisation and analyses are only pushed complete.
    STATE.lock().unwrap_or_else(|e| e.into_inner())
}

impl State {
    /// The cached analysis of this pattern (analysed now if it is not cached), moved to the
    /// most-recently-used end.
    fn analysis(&mut self, n: usize, irn: &[i32], icn: &[i32]) -> Result<usize, PatternError> {
        let hit = self
            .analyses
            .iter()
            .position(|a| a.n == n && a.irn == irn && a.icn == icn);
        let an = match hit {
            Some(at) => self.analyses.remove(at),
            None => Analysis::new(n, irn, icn)?,
        };
        if self.analyses.len() >= CACHED_PATTERNS {
            self.analyses.remove(0);
        }
        self.analyses.push(an);
        Ok(self.analyses.len() - 1)
    }
}

#[cfg(test)]
mod tests;
