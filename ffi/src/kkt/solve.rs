//! The solve with a factor of [`super::frontal`], read from the flat arrays alone (so
//! that `ma27cd`, which sees only Ipopt's `A` and `IW`, can run it): forward substitution with
//! L, the block-diagonal D⁻¹, backward substitution with Lᵀ. Every index is checked once
//! before the passes, so a corrupted array is refused instead of read out of bounds.

use super::frontal::{HEADER, MAGIC, RECORD_HEADER};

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
