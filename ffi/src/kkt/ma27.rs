//! The four MA27 routines Ipopt 3.11 calls (Fortran convention: every argument by pointer,
//! `int` indices, 1-based), over the cached [`Analysis`](super::analysis::Analysis) and the
//! [`frontal`](super::frontal) factorisation.
//!
//! What each one keeps of MA27's contract (the parts Ipopt's `Ma27TSolverInterface` reads):
//! * `ma27id`: defaults; `CNTL(1)` = 0.1 (Ipopt overwrites it with its pivot tolerance),
//!   `CNTL(3)` = our zero-pivot tolerance ([`PivotSettings::zero_pivot_tolerance`]).
//! * `ma27ad`: `INFO(5)`, `INFO(6)`: the reals and integers the factor needs without delayed
//!   pivots (Ipopt allocates five times these); `INFO(1)` = 1 for out-of-range indices, which
//!   Ipopt treats as fatal. `IKEEP` gets the elimination order (1-based positions); nothing
//!   reads it back: the factorisation finds the analysis by its pattern.
//! * `ma27bd`: `INFO(1)` = 0 and `INFO(15)` = negative eigenvalues; −3 / −4 with `INFO(2)` the
//!   integers / reals needed when `IW` / `A` is too small (Ipopt grows it and calls again); −5
//!   with `INFO(2)` the elimination step for a singular matrix; −1 for anything unexpected
//!   (a panic is caught here and reported so, never unwound into Ipopt).
//! * `ma27cd`: the solve, in place; the factor is read from `A` and `IW` alone. A solve that
//!   cannot run (not our factor, or a panic) fills the right-hand side with NaN, which Ipopt
//!   reports as an invalid number instead of using a wrong step.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::slice;

use super::{frontal, solve, state, PatternError, PivotSettings, Recorded, SymmetricTriplets};

type Int = i32;

type Ma27Id = unsafe extern "C" fn(*mut Int, *mut f64);
type Ma27Ad = unsafe extern "C" fn(
    *mut Int,
    *mut Int,
    *const Int,
    *const Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut f64,
    *mut Int,
    *mut f64,
);
type Ma27Bd = unsafe extern "C" fn(
    *mut Int,
    *mut Int,
    *const Int,
    *const Int,
    *mut f64,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut f64,
    *mut Int,
);
type Ma27Cd = unsafe extern "C" fn(
    *mut Int,
    *mut f64,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut f64,
    *mut Int,
    *mut f64,
    *mut Int,
    *mut Int,
    *mut Int,
    *mut f64,
);

extern "C" {
    /// `HSLLoader.h`: `void LSL_setMA27(ma27ad_t, ma27bd_t, ma27cd_t, ma27id_t)`.
    fn LSL_setMA27(ad: Ma27Ad, bd: Ma27Bd, cd: Ma27Cd, id: Ma27Id);
}

pub(super) fn register() {
    // SAFETY: the four functions have the signatures of `HSLLoader.h`'s typedefs and live for
    // the whole process.
    unsafe { LSL_setMA27(ma27ad, ma27bd, ma27cd, ma27id) }
}

const LICNTL: usize = 30;
const LCNTL: usize = 5;
const LINFO: usize = 20;

unsafe extern "C" fn ma27id(icntl: *mut Int, cntl: *mut f64) {
    let _ = catch_unwind(|| {
        // SAFETY: MA27's ICNTL(30) and CNTL(5), allocated by Ipopt.
        let (icntl, cntl) = unsafe {
            (
                slice::from_raw_parts_mut(icntl, LICNTL),
                slice::from_raw_parts_mut(cntl, LCNTL),
            )
        };
        icntl.fill(0);
        icntl[0] = 6;
        icntl[1] = 6;
        cntl.fill(0.0);
        cntl[0] = 0.1;
        cntl[1] = 1.0;
        cntl[2] = PivotSettings::DEFAULT_ZERO;
    });
}

/// Clamps a size to what fits an `int`.
fn int(x: usize) -> Int {
    Int::try_from(x).unwrap_or(Int::MAX)
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn ma27ad(
    n: *mut Int,
    nz: *mut Int,
    irn: *const Int,
    icn: *const Int,
    _iw: *mut Int,
    _liw: *mut Int,
    ikeep: *mut Int,
    _iw1: *mut Int,
    nsteps: *mut Int,
    _iflag: *mut Int,
    _icntl: *mut Int,
    _cntl: *mut f64,
    info: *mut Int,
    ops: *mut f64,
) {
    // SAFETY: INFO(20), allocated by the caller.
    let info = unsafe { slice::from_raw_parts_mut(info, LINFO) };
    info.fill(0);
    let result = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: scalars by pointer, arrays of the lengths MA27 documents.
        let (n, nz) = unsafe { (*n, *nz) };
        if n < 1 {
            info[0] = -1;
            info[1] = n;
            return;
        }
        if nz < 0 {
            info[0] = -2;
            info[1] = nz;
            return;
        }
        let (n, nz) = (n as usize, nz as usize);
        let (irn, icn, ikeep) = unsafe {
            (
                slice::from_raw_parts(irn, nz),
                slice::from_raw_parts(icn, nz),
                slice::from_raw_parts_mut(ikeep, 3 * n),
            )
        };
        let mut st = state();
        match st.analysis(n, irn, icn) {
            Err(PatternError::OutOfRange(bad)) => {
                info[0] = 1;
                info[1] = int(bad);
            }
            Err(PatternError::BadSize) => info[0] = -1,
            Ok(at) => {
                let an = &st.analyses[at];
                ikeep.fill(0);
                for (p, &v) in an.order.iter().enumerate() {
                    ikeep[v as usize] = int(p + 1);
                }
                info[4] = int(an.factor_reals.max(nz));
                info[5] = int(an.factor_ints);
                info[6] = int(an.max_front);
                // SAFETY: scalars by pointer.
                unsafe {
                    *nsteps = 1;
                    *ops = an.flops;
                }
            }
        }
    }));
    if result.is_err() {
        info[0] = -1;
    }
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn ma27bd(
    n: *mut Int,
    nz: *mut Int,
    irn: *const Int,
    icn: *const Int,
    a: *mut f64,
    la: *mut Int,
    iw: *mut Int,
    liw: *mut Int,
    _ikeep: *mut Int,
    _nsteps: *mut Int,
    maxfrt: *mut Int,
    _iw1: *mut Int,
    _icntl: *mut Int,
    cntl: *mut f64,
    info: *mut Int,
) {
    // SAFETY: INFO(20), allocated by the caller.
    let info = unsafe { slice::from_raw_parts_mut(info, LINFO) };
    info.fill(0);
    let result = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: scalars by pointer; Ipopt's arrays have the lengths it passes.
        let (n, nz, la, liw) = unsafe { (*n, *nz, *la, *liw) };
        if n < 1 || nz < 0 || la < nz || liw < 0 {
            info[0] = -1;
            return;
        }
        let (n, nz) = (n as usize, nz as usize);
        let (irn, icn, a, iw, cntl) = unsafe {
            (
                slice::from_raw_parts(irn, nz),
                slice::from_raw_parts(icn, nz),
                slice::from_raw_parts_mut(a, la as usize),
                slice::from_raw_parts_mut(iw, liw as usize),
                slice::from_raw_parts(cntl, LCNTL),
            )
        };
        let settings = PivotSettings {
            threshold: cntl[0],
            zero_pivot_tolerance: cntl[2],
            waiting_before_two_by_two: PivotSettings::DEFAULT_WAITING,
        };
        let mut guard = state();
        let st = &mut *guard;
        let at = match st.analysis(n, irn, icn) {
            Ok(at) => at,
            Err(_) => {
                info[0] = -1;
                return;
            }
        };
        let outcome = st.workspace.factor(&st.analyses[at], &a[..nz], &settings);
        if let Some(rec) = st.recording.as_mut() {
            if rec.kept.len() < rec.limit {
                rec.kept.push(Recorded {
                    matrix: SymmetricTriplets {
                        n,
                        rows: irn.iter().map(|&i| i as usize - 1).collect(),
                        cols: icn.iter().map(|&j| j as usize - 1).collect(),
                        values: a[..nz].to_vec(),
                    },
                    settings,
                    outcome,
                });
            }
        }
        let ws = &st.workspace;
        match outcome {
            frontal::Outcome::Singular { step } => {
                info[0] = -5;
                info[1] = int(step);
            }
            frontal::Outcome::Factored {
                negative_eigenvalues,
            } => {
                if ws.ints.len() > iw.len() {
                    info[0] = -3;
                    info[1] = int(ws.ints.len());
                } else if ws.reals.len() > a.len() {
                    info[0] = -4;
                    info[1] = int(ws.reals.len());
                } else {
                    iw[..ws.ints.len()].copy_from_slice(&ws.ints);
                    a[..ws.reals.len()].copy_from_slice(&ws.reals);
                    info[14] = int(negative_eigenvalues);
                    // SAFETY: a scalar by pointer.
                    unsafe { *maxfrt = int(ws.max_front.max(1)) };
                }
            }
        }
    }));
    if result.is_err() {
        info[0] = -1;
    }
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn ma27cd(
    n: *mut Int,
    a: *mut f64,
    la: *mut Int,
    iw: *mut Int,
    liw: *mut Int,
    _w: *mut f64,
    _maxfrt: *mut Int,
    rhs: *mut f64,
    _iw1: *mut Int,
    _nsteps: *mut Int,
    _icntl: *mut Int,
    _cntl: *mut f64,
) {
    // SAFETY: scalars by pointer; the arrays have the lengths Ipopt passes.
    let n = unsafe { *n };
    if n < 1 {
        return;
    }
    let rhs = unsafe { slice::from_raw_parts_mut(rhs, n as usize) };
    let result = catch_unwind(AssertUnwindSafe(|| {
        let (la, liw) = unsafe { (*la, *liw) };
        if la < 0 || liw < 0 {
            return false;
        }
        let (a, iw) = unsafe {
            (
                slice::from_raw_parts(a, la as usize),
                slice::from_raw_parts(iw, liw as usize),
            )
        };
        solve::solve(iw, a, rhs).is_ok()
    }));
    if !matches!(result, Ok(true)) {
        rhs.fill(f64::NAN);
    }
}
