//! Numeric LDLᵀ of a symmetric indefinite matrix by the frontal method on the order of an
//! [`Analysis`], with 1×1 and 2×2 pivots (the solve is [`super::solve`]).
//!
//! Variables enter a dense front in elimination order; the entries whose later variable is the
//! one entering are assembled; a variable whose neighbours have all entered is *fully summed*
//! and may be pivoted. A pivot is accepted by MA27's threshold test (Duff and Reid): a 1×1
//! pivot `d` when `|d| >= u · max |column|`, a 2×2 block `P` when `|P⁻¹| · (column maxima)
//! <= 1/u`, with `u` the pivot tolerance Ipopt sets (and raises). A pivot that fails waits in
//! the front for later steps (a *delayed* pivot). When every variable has entered, whatever is
//! left is factored by Bunch–Kaufman pivoting on the dense remainder, which always finds a
//! pivot unless a column is zero. A fully summed column whose entries are all at most
//! `zero_pivot_tolerance` times the largest original entry of its row is numerically zero: the
//! matrix is singular. The inertia is counted from the signs of the pivots (Sylvester's law of
//! inertia: `A = L D Lᵀ` has the inertia of `D`).
//!
//! Only the non-zeros of a pivot's column are updated and stored, so the work follows the
//! matrix's band, not the front's size.
//!
//! The factor is written to two flat arrays laid out as MA27 keeps its factor (reals in `A`,
//! integers in `IW`), so that it survives in Ipopt's own buffers between `ma27bd` and `ma27cd`:
//! integers `[MAGIC, n, blocks, ints used, reals used, table offset]`, then one record per
//! pivot block `[kind, v, w, len, reals offset, len row indices]`, then the start of each
//! record; reals per record `[D⁻¹ (1 or 3 values), L column(s) (len or 2·len values)]`.

use super::analysis::Analysis;

/// Integers before the first record.
pub const HEADER: usize = 6;
/// Integers of a record before its row indices (its entry in the table is one more).
pub const RECORD_HEADER: usize = 5;
/// Marks an `IW` array that holds one of our factors.
pub const MAGIC: i32 = 0x4B4B_5431;
/// Bunch–Kaufman's α = (1 + √17)/8, which bounds element growth by 2.57 per step.
const BK_ALPHA: f64 = 0.640_388_203_202_208;
const NONE: u32 = u32::MAX;

/// The numeric choices of one factorisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotSettings {
    /// Threshold `u` of the pivot test (MA27's `CNTL(1)`, which Ipopt sets to its
    /// `ma27_pivtol`, 1e-8 by default, and raises towards `ma27_pivtolmax` when it wants a more
    /// accurate factor). Values at or below 0 accept any non-zero pivot; above 0.5 are taken as
    /// 0.5.
    pub threshold: f64,
    /// A fully summed column whose entries are all at most this times the largest original
    /// entry of its row is zero (the matrix is singular); also the relative size below which a
    /// 2×2 determinant counts as cancelled. Our `CNTL(3)`; default [`PivotSettings::DEFAULT_ZERO`].
    pub zero_pivot_tolerance: f64,
    /// 2×2 pivots are tried only while more than this many fully summed variables wait in
    /// the front. A zero-diagonal row of the constraint block waits a few steps until its
    /// neighbours are eliminated and then passes as a 1×1 pivot; trying it as a 2×2 pivot at
    /// every step first cost more than waiting. Default [`PivotSettings::DEFAULT_WAITING`].
    pub waiting_before_two_by_two: usize,
}

impl PivotSettings {
    /// Measured on the OCP's KKT matrices (docs/decisions/kkt-solver.md).
    pub const DEFAULT_WAITING: usize = 4;

    /// This threshold with the other settings at their defaults.
    pub fn with_threshold(threshold: f64) -> PivotSettings {
        PivotSettings {
            threshold,
            zero_pivot_tolerance: Self::DEFAULT_ZERO,
            waiting_before_two_by_two: Self::DEFAULT_WAITING,
        }
    }
    /// About 450 units in the last place: rounding left over where exact arithmetic cancels.
    pub const DEFAULT_ZERO: f64 = 1e-13;
}

/// How a factorisation ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Factored; the number of negative eigenvalues of the matrix.
    Factored { negative_eigenvalues: usize },
    /// A numerically zero column at this elimination step: the matrix is singular.
    Singular { step: usize },
}

/// Buffers of the factorisation, reused between calls (they only grow).
#[derive(Debug)]
pub struct Workspace {
    /// Dense symmetric front, both triangles, column-major with leading dimension `cap`,
    /// indexed by slot. A free slot's row and column are zero, so a variable entering one
    /// needs no clearing, and a pivot clears only its column's non-zeros.
    front: Vec<f64>,
    cap: usize,
    /// Slots `0..used` have been handed out; those in `free` are empty again.
    used: usize,
    free: Vec<u32>,
    /// Variable in each slot (NONE when free), whether it is a candidate, and whether its
    /// column changed since it last failed the pivot test (only then is it tried again).
    slot_var: Vec<u32>,
    slot_candidate: Vec<bool>,
    slot_changed: Vec<bool>,
    /// Slot of each variable (NONE when not in the front).
    loc: Vec<u32>,
    /// Variables in the front.
    live: usize,
    /// Fully summed variables not yet pivoted.
    candidates: Vec<u32>,
    /// Largest original entry of each row.
    row_max: Vec<f64>,
    /// Slots of the non-zero rows of the current pivot column(s), and their values: the
    /// first `nrows` entries of each (the buffers are `cap` long, written without a push).
    rows: Vec<u32>,
    vals: Vec<f64>,
    vals2: Vec<f64>,
    nrows: usize,
    /// The factor, in the layout of the module docs.
    pub ints: Vec<i32>,
    pub reals: Vec<f64>,
    /// Record starts, appended to `ints` at the end.
    table: Vec<i32>,
    /// Largest front of the last factorisation.
    pub max_front: usize,
}

/// What one pass over a front column found (off the diagonal).
struct Scan {
    /// Largest |entry| and its slot.
    all: f64,
    all_at: usize,
    /// Largest |entry| over candidate rows and its slot.
    summed: f64,
    summed_at: Option<usize>,
}

/// A pivot taken by the threshold test: the negative eigenvalues it adds, and for a 2×2
/// pivot the other variable.
enum Pivoted {
    One(usize),
    Two(usize, u32),
}

/// Panics unless every slot in `rows` indexes a row and column of the `cap`-wide `front`,
/// which makes [`sub_symmetric`] on any two of them sound. (They do by construction: `scan`
/// writes slots below `used <= cap`; the check costs one pass over a pivot's column, its
/// update a pass per pair.)
#[inline(always)]
fn check_slots(front: &[f64], cap: usize, rows: &[u32]) {
    assert!(front.len() >= cap * cap && rows.iter().all(|&i| (i as usize) < cap));
}

/// Subtracts `u` from the front's entries (i, j) and (j, i), without bounds checks: the
/// update of a pivot's pairs is the factorisation's inner loop.
///
/// # Safety
/// `i < cap`, `j < cap` and `front.len() >= cap * cap` ([`check_slots`]).
#[inline(always)]
unsafe fn sub_symmetric(front: &mut [f64], cap: usize, i: usize, j: usize, u: f64) {
    debug_assert!(i < cap && j < cap && front.len() >= cap * cap);
    // SAFETY: i + j·cap and j + i·cap are below cap² <= front.len() (the caller's contract).
    unsafe {
        *front.get_unchecked_mut(i + j * cap) -= u;
        *front.get_unchecked_mut(j + i * cap) -= u;
    }
}

impl Workspace {
    pub const fn new() -> Workspace {
        Workspace {
            front: Vec::new(),
            cap: 0,
            used: 0,
            free: Vec::new(),
            slot_var: Vec::new(),
            slot_candidate: Vec::new(),
            slot_changed: Vec::new(),
            loc: Vec::new(),
            live: 0,
            candidates: Vec::new(),
            row_max: Vec::new(),
            rows: Vec::new(),
            vals: Vec::new(),
            vals2: Vec::new(),
            nrows: 0,
            ints: Vec::new(),
            reals: Vec::new(),
            table: Vec::new(),
            max_front: 0,
        }
    }

    fn at(&self, i: usize, j: usize) -> f64 {
        self.front[i + j * self.cap]
    }

    fn reset(&mut self, n: usize, cap: usize) {
        if cap > self.cap {
            self.cap = cap;
            self.front.clear();
            self.front.resize(cap * cap, 0.0);
        } else {
            // A factorisation that stopped early (singular) leaves entries behind.
            for j in 0..self.used {
                self.front[j * self.cap..j * self.cap + self.used].fill(0.0);
            }
        }
        self.used = 0;
        self.free.clear();
        self.slot_var.clear();
        self.slot_var.resize(self.cap, NONE);
        self.slot_candidate.clear();
        self.slot_candidate.resize(self.cap, false);
        self.slot_changed.clear();
        self.slot_changed.resize(self.cap, true);
        self.resize_column_buffers();
        self.loc.clear();
        self.loc.resize(n, NONE);
        self.live = 0;
        self.candidates.clear();
        self.row_max.clear();
        self.row_max.resize(n, 0.0);
        self.ints.clear();
        self.ints.extend_from_slice(&[MAGIC, n as i32, 0, 0, 0, 0]);
        self.reals.clear();
        self.table.clear();
        self.max_front = 0;
    }

    fn grow(&mut self) {
        let old = self.cap;
        let cap = 2 * old.max(1);
        let mut front = vec![0.0; cap * cap];
        for j in 0..self.used {
            front[j * cap..j * cap + self.used]
                .copy_from_slice(&self.front[j * old..j * old + self.used]);
        }
        self.front = front;
        self.cap = cap;
        self.slot_var.resize(cap, NONE);
        self.slot_candidate.resize(cap, false);
        self.slot_changed.resize(cap, true);
        self.resize_column_buffers();
    }

    /// The pivot-column buffers hold a whole front column.
    fn resize_column_buffers(&mut self) {
        for b in [&mut self.vals, &mut self.vals2] {
            b.resize(self.cap, 0.0);
        }
        self.rows.resize(self.cap, 0);
        self.nrows = 0;
    }

    /// Puts variable `v` into a free slot (whose row and column are zero).
    #[inline(always)]
    fn enter(&mut self, v: u32) {
        let s = match self.free.pop() {
            Some(s) => s as usize,
            None => {
                if self.used == self.cap {
                    self.grow();
                }
                self.used += 1;
                self.used - 1
            }
        };
        self.slot_var[s] = v;
        self.loc[v as usize] = s as u32;
        self.live += 1;
        self.max_front = self.max_front.max(self.live);
    }

    /// Frees slot `p`, whose row and column have been cleared.
    #[inline(always)]
    fn release(&mut self, p: usize) {
        let v = self.slot_var[p];
        self.loc[v as usize] = NONE;
        self.slot_var[p] = NONE;
        self.slot_candidate[p] = false;
        self.slot_changed[p] = true;
        self.free.push(p as u32);
        self.live -= 1;
    }

    #[inline(always)]
    fn mark_candidate(&mut self, v: u32) {
        self.candidates.push(v);
        self.slot_candidate[self.loc[v as usize] as usize] = true;
    }

    /// One pass over column `p`: its non-zero rows off the diagonal into `rows` (values into
    /// `vals`), and the largest entries.
    #[inline(always)]
    fn scan(&mut self, p: usize) -> Scan {
        let (cap, used) = (self.cap, self.used);
        let col = &self.front[p * cap..p * cap + used];
        let candidate = &self.slot_candidate[..used];
        let (rows, vals) = (&mut self.rows[..used], &mut self.vals[..used]);
        let mut sc = Scan {
            all: 0.0,
            all_at: p,
            summed: 0.0,
            summed_at: None,
        };
        let mut n = 0;
        for (i, &x) in col.iter().enumerate() {
            if x != 0.0 && i != p {
                rows[n] = i as u32;
                vals[n] = x;
                n += 1;
                let a = x.abs();
                if a > sc.all {
                    sc.all = a;
                    sc.all_at = i;
                }
                if a > sc.summed && candidate[i] {
                    sc.summed = a;
                    sc.summed_at = Some(i);
                }
            }
        }
        self.nrows = n;
        sc
    }

    /// One pass over columns `p` and `q`: the rows other than `p`, `q` where either is
    /// non-zero into `rows` (values into `vals`, `vals2`), and each column's largest entry there.
    #[inline(always)]
    fn scan2(&mut self, p: usize, q: usize) -> (f64, f64) {
        let (cap, used) = (self.cap, self.used);
        let (rows, vals, vals2) = (
            &mut self.rows[..used],
            &mut self.vals[..used],
            &mut self.vals2[..used],
        );
        let (mut mp, mut mq) = (0.0f64, 0.0f64);
        let mut n = 0;
        for i in 0..used {
            let (x, y) = (self.front[i + p * cap], self.front[i + q * cap]);
            if (x != 0.0 || y != 0.0) && i != p && i != q {
                rows[n] = i as u32;
                vals[n] = x;
                vals2[n] = y;
                n += 1;
                mp = mp.max(x.abs());
                mq = mq.max(y.abs());
            }
        }
        self.nrows = n;
        (mp, mq)
    }

    #[inline(always)]
    fn push_record(&mut self, kind: i32, v: u32, w: Option<u32>) {
        debug_assert!(v != NONE && w != Some(NONE), "pivot on a free slot");
        self.table.push(self.ints.len() as i32);
        self.ints.extend_from_slice(&[
            kind,
            v as i32,
            w.map_or(-1, |w| w as i32),
            self.nrows as i32,
            self.reals.len() as i32,
        ]);
        let slot_var = &self.slot_var;
        self.ints.extend(self.rows[..self.nrows].iter().map(|&i| {
            debug_assert_ne!(slot_var[i as usize], NONE, "row slot {i} is free");
            slot_var[i as usize] as i32
        }));
    }

    /// Eliminates the 1×1 pivot in slot `p`; `rows`/`vals` hold its column (from [`scan`]).
    #[inline(always)]
    fn pivot1(&mut self, p: usize) {
        let cap = self.cap;
        let dinv = 1.0 / self.at(p, p);
        self.push_record(1, self.slot_var[p], None);
        self.reals.push(dinv);
        let nr = self.nrows;
        self.reals.extend(self.vals[..nr].iter().map(|&x| x * dinv));
        let (front, rows, vals) = (&mut self.front, &self.rows[..nr], &self.vals[..nr]);
        check_slots(front, cap, rows);
        // Each product once, subtracted from both triangles: the front stays exactly
        // symmetric, so a column's zeros are its row's (which clearing a pivot relies on).
        for (t, (&j, &xj)) in rows.iter().zip(vals).enumerate() {
            let (j, lj) = (j as usize, xj * dinv);
            for (&i, &xi) in rows[..t].iter().zip(&vals[..t]) {
                // SAFETY: `check_slots` above.
                unsafe { sub_symmetric(front, cap, i as usize, j, xi * lj) };
            }
            front[j + j * cap] -= xj * lj;
        }

        for &i in rows {
            front[i as usize + p * cap] = 0.0;
            front[p + i as usize * cap] = 0.0;
            self.slot_changed[i as usize] = true;
        }
        front[p + p * cap] = 0.0;
        self.release(p);
    }

    /// Eliminates the 2×2 pivot on slots `p` and `q`; `rows`/`vals`/`vals2` hold their
    /// columns (from [`scan2`]).
    #[inline(always)]
    fn pivot2(&mut self, p: usize, q: usize) {
        let cap = self.cap;
        let (a, b, c) = (self.at(p, p), self.at(q, p), self.at(q, q));
        let det = a * c - b * b;
        let (i11, i12, i22) = (c / det, -b / det, a / det);
        self.push_record(2, self.slot_var[p], Some(self.slot_var[q]));
        self.reals.extend_from_slice(&[i11, i12, i22]);
        let nr = self.nrows;
        for (&x, &y) in self.vals[..nr].iter().zip(&self.vals2[..nr]) {
            self.reals.push(x * i11 + y * i12);
            self.reals.push(x * i12 + y * i22);
        }
        let (front, rows) = (&mut self.front, &self.rows[..nr]);
        let (vals, vals2) = (&self.vals[..nr], &self.vals2[..nr]);
        check_slots(front, cap, rows);
        for (t, &j) in rows.iter().enumerate() {
            let (xj, yj) = (vals[t], vals2[t]);
            let (lp, lq) = (xj * i11 + yj * i12, xj * i12 + yj * i22);
            let j = j as usize;
            for (u, &i) in rows[..t].iter().enumerate() {
                let d = vals[u] * lp + vals2[u] * lq;
                // SAFETY: `check_slots` above.
                unsafe { sub_symmetric(front, cap, i as usize, j, d) };
            }
            front[j + j * cap] -= xj * lp + yj * lq;
        }

        for &i in rows {
            let i = i as usize;
            self.slot_changed[i] = true;
            for s in [p, q] {
                front[i + s * cap] = 0.0;
                front[s + i * cap] = 0.0;
            }
        }
        for (i, j) in [(p, p), (p, q), (q, p), (q, q)] {
            front[i + j * cap] = 0.0;
        }
        self.release(p);
        self.release(q);
    }

    /// Negative eigenvalues of the 2×2 block [[a, b], [b, c]].
    fn negatives2(a: f64, b: f64, c: f64) -> usize {
        let det = a * c - b * b;
        if det < 0.0 {
            1
        } else if a + c < 0.0 {
            2
        } else {
            0
        }
    }

    /// Tries to pivot on fully summed variable `v` by the threshold test: `None` for a delay,
    /// `Err` for a zero column.
    #[inline(always)]
    fn try_threshold(
        &mut self,
        v: u32,
        s: &PivotSettings,
        two_by_two: bool,
    ) -> Result<Option<Pivoted>, ()> {
        let p = self.loc[v as usize] as usize;
        let d = self.at(p, p);
        if (d == 0.0 && !two_by_two) || !self.slot_changed[p] {
            return Ok(None);
        }
        // Until a pivot touches this column again the same test fails the same way (a
        // candidate that failed before 2×2 pivots were allowed waits for a touch too).
        self.slot_changed[p] = false;
        let sc = self.scan(p);
        if d.abs().max(sc.all) <= s.zero_pivot_tolerance * self.row_max[v as usize] {
            return Err(());
        }
        let u = s.threshold.min(0.5);
        if d != 0.0 && d.abs() >= u * sc.all {
            self.pivot1(p);
            return Ok(Some(Pivoted::One(usize::from(d < 0.0))));
        }
        let Some(q) = sc.summed_at.filter(|_| two_by_two) else {
            return Ok(None);
        };
        let (b, c) = (self.at(q, p), self.at(q, q));
        let det = d * c - b * b;
        if det.abs() <= s.zero_pivot_tolerance * (d * c).abs().max(b * b) {
            return Ok(None);
        }
        let (mp, mq) = self.scan2(p, q);
        let bound = det.abs() / u.max(f64::MIN_POSITIVE);
        if c.abs() * mp + b.abs() * mq <= bound && b.abs() * mp + d.abs() * mq <= bound {
            let w = self.slot_var[q];
            let neg = Self::negatives2(d, b, c);
            self.pivot2(p, q);
            return Ok(Some(Pivoted::Two(neg, w)));
        }
        Ok(None)
    }

    /// Pivots on the front by Bunch–Kaufman, every variable being fully summed. Returns the
    /// negative eigenvalues added, or `Err` for a zero column.
    #[inline(always)]
    fn bunch_kaufman(&mut self, s: &PivotSettings) -> Result<usize, ()> {
        let p = (0..self.used)
            .find(|&i| self.slot_var[i] != NONE)
            .expect("a variable is left");
        let v = self.slot_var[p];
        let a = self.at(p, p);
        let sc = self.scan(p);
        let (lambda, r) = (sc.all, sc.all_at);
        if a.abs().max(lambda) <= s.zero_pivot_tolerance * self.row_max[v as usize] {
            return Err(());
        }
        if a.abs() >= BK_ALPHA * lambda {
            self.pivot1(p);
            return Ok(usize::from(a < 0.0));
        }
        let sigma = self.scan(r).all;
        let arr = self.at(r, r);
        if a.abs() * sigma >= BK_ALPHA * lambda * lambda {
            self.scan(p);
            self.pivot1(p);
            Ok(usize::from(a < 0.0))
        } else if arr.abs() >= BK_ALPHA * sigma {
            self.pivot1(r);
            Ok(usize::from(arr < 0.0))
        } else {
            let neg = Self::negatives2(a, self.at(r, p), arr);
            self.scan2(p, r);
            self.pivot2(p, r);
            Ok(neg)
        }
    }

    /// Factors the matrix with `values[k]` at the analysed pattern's entry `k`.
    pub fn factor(&mut self, an: &Analysis, values: &[f64], s: &PivotSettings) -> Outcome {
        // The same loops compiled for AVX2 where the CPU has it: the same operations in the
        // same order, so the same factor to the bit (`kkt::tests`), in fewer instructions
        // (docs/decisions/kkt-solver.md, "Vector units").
        #[cfg(target_arch = "x86_64")]
        if super::use_avx2() {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { self.factor_avx2(an, values, s) };
        }
        self.factor_inlined(an, values, s)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn factor_avx2(
        &mut self,
        an: &Analysis,
        values: &[f64],
        s: &PivotSettings,
    ) -> Outcome {
        self.factor_inlined(an, values, s)
    }

    /// [`Workspace::factor`], to be inlined into its AVX2 copy; the baseline copy.
    #[inline(always)]
    pub(super) fn factor_inlined(
        &mut self,
        an: &Analysis,
        values: &[f64],
        s: &PivotSettings,
    ) -> Outcome {
        let n = an.n;
        self.reset(n, an.max_front + 8);
        let mut negatives = 0usize;
        let mut step = 0usize;
        for p in 0..n {
            let v = an.order[p];
            self.enter(v);
            let cap = self.cap;
            for &(k, other) in
                &an.assembly[an.assembly_start[p] as usize..an.assembly_start[p + 1] as usize]
            {
                let x = values[k as usize];
                let (i, j) = (
                    self.loc[v as usize] as usize,
                    self.loc[other as usize] as usize,
                );
                self.front[i + j * cap] += x;
                if i != j {
                    self.front[j + i * cap] += x;
                }
                let ax = x.abs();
                for w in [v, other] {
                    let m = &mut self.row_max[w as usize];
                    *m = m.max(ax);
                }
            }
            for &w in &an.summed[an.summed_start[p] as usize..an.summed_start[p + 1] as usize] {
                self.mark_candidate(w);
            }
            // Pivot whatever passes; a pivot can make a delayed one pass, so repeat while any did.
            loop {
                let mut progress = false;
                let two_by_two = self.candidates.len() > s.waiting_before_two_by_two;
                let mut c = 0;
                while c < self.candidates.len() {
                    let v = self.candidates[c];
                    match self.try_threshold(v, s, two_by_two) {
                        Err(()) => return Outcome::Singular { step },
                        Ok(None) => c += 1,
                        Ok(Some(pivoted)) => {
                            progress = true;
                            self.candidates.swap_remove(c);
                            match pivoted {
                                Pivoted::One(neg) => {
                                    negatives += neg;
                                    step += 1;
                                }
                                Pivoted::Two(neg, w) => {
                                    negatives += neg;
                                    step += 2;
                                    if let Some(at) = self.candidates.iter().position(|&x| x == w) {
                                        self.candidates.swap_remove(at);
                                    }
                                }
                            }
                        }
                    }
                }
                if !progress || self.candidates.is_empty() {
                    break;
                }
            }
        }
        // Everything has entered; what remains is fully summed.
        self.candidates.clear();
        while self.live > 0 {
            match self.bunch_kaufman(s) {
                Err(()) => return Outcome::Singular { step },
                Ok(neg) => {
                    negatives += neg;
                    step += 1;
                }
            }
        }
        self.ints[2] = self.table.len() as i32;
        self.ints[5] = self.ints.len() as i32;
        let table = std::mem::take(&mut self.table);
        self.ints.extend_from_slice(&table);
        self.table = table;
        self.ints[3] = self.ints.len() as i32;
        self.ints[4] = self.reals.len() as i32;
        Outcome::Factored {
            negative_eigenvalues: negatives,
        }
    }
}
