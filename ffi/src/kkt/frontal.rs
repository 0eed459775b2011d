//! Numeric LDLᵀ of a symmetric indefinite matrix by the frontal method on the order of an
//! [`Analysis`], with 1×1 and 2×2 pivots, and the solve with the factor.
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
}

impl PivotSettings {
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
    /// Dense symmetric front, both triangles, column-major with leading dimension `cap`.
    front: Vec<f64>,
    cap: usize,
    /// Variables in the front, by front index, and the inverse map.
    fvar: Vec<u32>,
    loc: Vec<u32>,
    /// Fully summed variables not yet pivoted.
    candidates: Vec<u32>,
    /// Largest original entry of each row.
    row_max: Vec<f64>,
    /// Non-zero rows of the current pivot column(s).
    rows: Vec<u32>,
    /// The factor, in the layout of the module docs.
    pub ints: Vec<i32>,
    pub reals: Vec<f64>,
    /// Record starts, appended to `ints` at the end.
    table: Vec<i32>,
    /// Largest front of the last factorisation.
    pub max_front: usize,
}

impl Workspace {
    pub const fn new() -> Workspace {
        Workspace {
            front: Vec::new(),
            cap: 0,
            fvar: Vec::new(),
            loc: Vec::new(),
            candidates: Vec::new(),
            row_max: Vec::new(),
            rows: Vec::new(),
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
        self.cap = cap.max(1);
        self.front.clear();
        self.front.resize(self.cap * self.cap, 0.0);
        self.fvar.clear();
        self.loc.clear();
        self.loc.resize(n, NONE);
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
        let cap = 2 * old;
        let mut front = vec![0.0; cap * cap];
        for j in 0..self.fvar.len() {
            front[j * cap..j * cap + self.fvar.len()]
                .copy_from_slice(&self.front[j * old..j * old + self.fvar.len()]);
        }
        self.front = front;
        self.cap = cap;
    }

    /// Adds variable `v` to the front with an empty row and column.
    fn enter(&mut self, v: u32) {
        if self.fvar.len() == self.cap {
            self.grow();
        }
        let f = self.fvar.len();
        let cap = self.cap;
        for i in 0..=f {
            self.front[i + f * cap] = 0.0;
            self.front[f + i * cap] = 0.0;
        }
        self.fvar.push(v);
        self.loc[v as usize] = f as u32;
        self.max_front = self.max_front.max(f + 1);
    }

    /// Removes front index `p` by moving the last variable into its place.
    fn remove(&mut self, p: usize) {
        let q = self.fvar.len() - 1;
        let v = self.fvar[p];
        self.loc[v as usize] = NONE;
        if p != q {
            let cap = self.cap;
            let qq = self.front[q + q * cap];
            for i in 0..q {
                if i != p {
                    self.front[i + p * cap] = self.front[i + q * cap];
                    self.front[p + i * cap] = self.front[q + i * cap];
                }
            }
            self.front[p + p * cap] = qq;
            let u = self.fvar[q];
            self.fvar[p] = u;
            self.loc[u as usize] = p as u32;
        }
        self.fvar.pop();
    }

    /// Largest |entry| of front column `p` off the diagonal, and its row; also the largest
    /// over fully summed rows (candidates) with its row.
    fn column_max(&self, p: usize) -> (f64, usize, f64, Option<usize>) {
        let col = &self.front[p * self.cap..p * self.cap + self.fvar.len()];
        let (mut all, mut all_at, mut summed, mut summed_at) = (0.0f64, p, 0.0f64, None);
        for (i, &x) in col.iter().enumerate() {
            if i == p {
                continue;
            }
            let x = x.abs();
            if x > all {
                all = x;
                all_at = i;
            }
        }
        if all > 0.0 {
            for &c in &self.candidates {
                let i = self.loc[c as usize] as usize;
                if i != p && col[i].abs() > summed {
                    summed = col[i].abs();
                    summed_at = Some(i);
                }
            }
        }
        (all, all_at, summed, summed_at)
    }

    /// Largest |entry| of column `p` over rows other than `p` and `q`.
    fn column_max_except(&self, p: usize, q: usize) -> f64 {
        let col = &self.front[p * self.cap..p * self.cap + self.fvar.len()];
        col.iter()
            .enumerate()
            .filter(|&(i, _)| i != p && i != q)
            .fold(0.0f64, |m, (_, x)| m.max(x.abs()))
    }

    fn push_record(&mut self, kind: i32, v: u32, w: Option<u32>, len: usize) {
        self.table.push(self.ints.len() as i32);
        self.ints.extend_from_slice(&[
            kind,
            v as i32,
            w.map_or(-1, |w| w as i32),
            len as i32,
            self.reals.len() as i32,
        ]);
    }

    /// Eliminates the 1×1 pivot at front index `p`.
    fn pivot1(&mut self, p: usize) {
        let cap = self.cap;
        let f = self.fvar.len();
        let d = self.at(p, p);
        let dinv = 1.0 / d;
        self.rows.clear();
        for i in 0..f {
            if i != p && self.front[i + p * cap] != 0.0 {
                self.rows.push(i as u32);
            }
        }
        self.push_record(1, self.fvar[p], None, self.rows.len());
        for &i in &self.rows {
            self.ints.push(self.fvar[i as usize] as i32);
        }
        self.reals.push(dinv);
        for &i in &self.rows {
            self.reals.push(self.front[i as usize + p * cap] * dinv);
        }
        let (front, rows) = (&mut self.front, &self.rows);
        for &j in rows {
            let j = j as usize;
            let lj = front[j + p * cap] * dinv;
            for &i in rows {
                let i = i as usize;
                front[i + j * cap] -= front[i + p * cap] * lj;
            }
        }
        self.remove(p);
    }

    /// Eliminates the 2×2 pivot on front indices `p` and `q`.
    fn pivot2(&mut self, p: usize, q: usize) {
        let cap = self.cap;
        let f = self.fvar.len();
        let (a, b, c) = (self.at(p, p), self.at(q, p), self.at(q, q));
        let det = a * c - b * b;
        let (i11, i12, i22) = (c / det, -b / det, a / det);
        self.rows.clear();
        for i in 0..f {
            if i != p
                && i != q
                && (self.front[i + p * cap] != 0.0 || self.front[i + q * cap] != 0.0)
            {
                self.rows.push(i as u32);
            }
        }
        self.push_record(2, self.fvar[p], Some(self.fvar[q]), self.rows.len());
        for &i in &self.rows {
            self.ints.push(self.fvar[i as usize] as i32);
        }
        self.reals.extend_from_slice(&[i11, i12, i22]);
        for &i in &self.rows {
            let (xp, xq) = (
                self.front[i as usize + p * cap],
                self.front[i as usize + q * cap],
            );
            self.reals.push(xp * i11 + xq * i12);
            self.reals.push(xp * i12 + xq * i22);
        }
        let (front, rows) = (&mut self.front, &self.rows);
        for &j in rows {
            let j = j as usize;
            let (xp, xq) = (front[j + p * cap], front[j + q * cap]);
            let (lp, lq) = (xp * i11 + xq * i12, xp * i12 + xq * i22);
            for &i in rows {
                let i = i as usize;
                front[i + j * cap] -= front[i + p * cap] * lp + front[i + q * cap] * lq;
            }
        }
        self.remove(p.max(q));
        self.remove(p.min(q));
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

    /// Tries to pivot on fully summed variable `v` by the threshold test. Returns the
    /// negative eigenvalues added, `None` for a delay, `Err` for a zero column.
    fn try_threshold(&mut self, v: u32, s: &PivotSettings) -> Result<Option<usize>, ()> {
        let p = self.loc[v as usize] as usize;
        let d = self.at(p, p);
        let (all, _, summed, summed_at) = self.column_max(p);
        if d.abs().max(all) <= s.zero_pivot_tolerance * self.row_max[v as usize] {
            return Err(());
        }
        let u = s.threshold.min(0.5);
        if d != 0.0 && d.abs() >= u * all {
            self.pivot1(p);
            return Ok(Some(usize::from(d < 0.0)));
        }
        let Some(q) = summed_at else { return Ok(None) };
        let (b, c) = (self.at(q, p), self.at(q, q));
        let det = d * c - b * b;
        if det.abs() <= s.zero_pivot_tolerance * (d * c).abs().max(b * b) || summed == 0.0 {
            return Ok(None);
        }
        let (mp, mq) = (self.column_max_except(p, q), self.column_max_except(q, p));
        let bound = det.abs() / u.max(f64::MIN_POSITIVE);
        if c.abs() * mp + b.abs() * mq <= bound && b.abs() * mp + d.abs() * mq <= bound {
            let neg = Self::negatives2(d, b, c);
            let w = self.fvar[q];
            self.candidates.retain(|&x| x != w);
            self.pivot2(p, q);
            return Ok(Some(neg));
        }
        Ok(None)
    }

    /// Pivots on the front by Bunch–Kaufman, every variable being fully summed. Returns the
    /// negative eigenvalues added, or `Err` for a zero column.
    fn bunch_kaufman(&mut self, s: &PivotSettings) -> Result<usize, ()> {
        let p = 0;
        let v = self.fvar[p];
        let a = self.at(p, p);
        let (lambda, r, _, _) = self.column_max(p);
        if a.abs().max(lambda) <= s.zero_pivot_tolerance * self.row_max[v as usize] {
            return Err(());
        }
        if a.abs() >= BK_ALPHA * lambda {
            self.pivot1(p);
            return Ok(usize::from(a < 0.0));
        }
        let sigma = self.column_max_except(r, r);
        let arr = self.at(r, r);
        if a.abs() * sigma >= BK_ALPHA * lambda * lambda {
            self.pivot1(p);
            Ok(usize::from(a < 0.0))
        } else if arr.abs() >= BK_ALPHA * sigma {
            self.pivot1(r);
            Ok(usize::from(arr < 0.0))
        } else {
            let neg = Self::negatives2(a, self.at(r, p), arr);
            self.pivot2(p, r);
            Ok(neg)
        }
    }

    /// Factors the matrix with `values[k]` at the analysed pattern's entry `k`.
    pub fn factor(&mut self, an: &Analysis, values: &[f64], s: &PivotSettings) -> Outcome {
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
            self.candidates.extend_from_slice(
                &an.summed[an.summed_start[p] as usize..an.summed_start[p + 1] as usize],
            );
            // Pivot whatever passes; a pivot can make a delayed one pass, so repeat while any did.
            loop {
                let mut progress = false;
                let mut c = 0;
                while c < self.candidates.len() {
                    let v = self.candidates[c];
                    match self.try_threshold(v, s) {
                        Err(()) => return Outcome::Singular { step },
                        Ok(Some(neg)) => {
                            negatives += neg;
                            step += 1;
                            progress = true;
                            if let Some(at) = self.candidates.iter().position(|&x| x == v) {
                                self.candidates.remove(at);
                            }
                        }
                        Ok(None) => c += 1,
                    }
                }
                if !progress || self.candidates.is_empty() {
                    break;
                }
            }
        }
        // Everything has entered; what remains is fully summed.
        self.candidates.clear();
        while !self.fvar.is_empty() {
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

/// Why a factor cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NotAFactor;

/// Solves `A x = rhs` in place with a factor in the layout of the module docs.
pub fn solve(ints: &[i32], reals: &[f64], rhs: &mut [f64]) -> Result<(), NotAFactor> {
    if ints.len() < HEADER || ints[0] != MAGIC || ints[1] as usize != rhs.len() {
        return Err(NotAFactor);
    }
    let (blocks, used_i, used_r, table) = (
        ints[2] as usize,
        ints[3] as usize,
        ints[4] as usize,
        ints[5] as usize,
    );
    if used_i > ints.len() || used_r > reals.len() || table + blocks != used_i {
        return Err(NotAFactor);
    }
    let (ints, reals) = (&ints[..used_i], &reals[..used_r]);
    let n = rhs.len();
    let record = |b: usize| -> Result<(i32, usize, usize, &[i32], usize), NotAFactor> {
        let s = ints[table + b] as usize;
        let head = ints.get(s..s + RECORD_HEADER).ok_or(NotAFactor)?;
        let (kind, v, w, len, off) = (
            head[0],
            head[1],
            head[2],
            head[3] as usize,
            head[4] as usize,
        );
        let idx = ints
            .get(s + RECORD_HEADER..s + RECORD_HEADER + len)
            .ok_or(NotAFactor)?;
        let need = if kind == 1 { 1 + len } else { 3 + 2 * len };
        if v < 0
            || v as usize >= n
            || (kind == 2 && (w < 0 || w as usize >= n))
            || off + need > reals.len()
        {
            return Err(NotAFactor);
        }
        Ok((kind, v as usize, w.max(0) as usize, idx, off))
    };
    // Check every index once, so the passes below cannot go out of bounds.
    for b in 0..blocks {
        let (_, _, _, idx, _) = record(b)?;
        if idx.iter().any(|&i| i < 0 || i as usize >= n) {
            return Err(NotAFactor);
        }
    }
    for b in 0..blocks {
        let (kind, v, w, idx, off) = record(b)?;
        if kind == 1 {
            let x = rhs[v];
            for (t, &i) in idx.iter().enumerate() {
                rhs[i as usize] -= reals[off + 1 + t] * x;
            }
        } else {
            let (xv, xw) = (rhs[v], rhs[w]);
            for (t, &i) in idx.iter().enumerate() {
                rhs[i as usize] -= reals[off + 3 + 2 * t] * xv + reals[off + 4 + 2 * t] * xw;
            }
        }
    }
    for b in 0..blocks {
        let (kind, v, w, _, off) = record(b)?;
        if kind == 1 {
            rhs[v] *= reals[off];
        } else {
            let (xv, xw) = (rhs[v], rhs[w]);
            rhs[v] = reals[off] * xv + reals[off + 1] * xw;
            rhs[w] = reals[off + 1] * xv + reals[off + 2] * xw;
        }
    }
    for b in (0..blocks).rev() {
        let (kind, v, w, idx, off) = record(b)?;
        if kind == 1 {
            let mut x = rhs[v];
            for (t, &i) in idx.iter().enumerate() {
                x -= reals[off + 1 + t] * rhs[i as usize];
            }
            rhs[v] = x;
        } else {
            let (mut xv, mut xw) = (rhs[v], rhs[w]);
            for (t, &i) in idx.iter().enumerate() {
                let y = rhs[i as usize];
                xv -= reals[off + 3 + 2 * t] * y;
                xw -= reals[off + 4 + 2 * t] * y;
            }
            rhs[v] = xv;
            rhs[w] = xw;
        }
    }
    Ok(())
}
