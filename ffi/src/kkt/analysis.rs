//! Symbolic analysis of one sparsity pattern: an elimination order that keeps the front small
//! (reverse Cuthill–McKee from a pseudo-peripheral vertex, which for the stage-ordered KKT
//! matrix of an optimal control problem walks the horizon stage by stage), and the frontal
//! plan for it: at which step each entry is assembled and each variable becomes fully summed.
//! Computed once per pattern and cached (see [`super`]); the numbers never depend on values.

/// Why a pattern cannot be analysed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PatternError {
    /// An index outside `1..=n` (count of such entries); MA27's warning +1.
    OutOfRange(usize),
    /// `n` < 1 or the two index arrays differ in length.
    BadSize,
}

/// The frontal plan of one pattern (all indices 0-based).
#[derive(Debug)]
pub struct Analysis {
    pub n: usize,
    /// The pattern as given (1-based), to tell hash collisions apart.
    pub irn: Vec<i32>,
    pub icn: Vec<i32>,
    /// Elimination position -> variable.
    pub order: Vec<u32>,
    /// Entries assembled when the variable at step `p` enters the front:
    /// `assembly[assembly_start[p]..assembly_start[p + 1]]`, each (entry index, other variable).
    pub assembly_start: Vec<u32>,
    pub assembly: Vec<(u32, u32)>,
    /// Variables that become fully summed (every neighbour has entered) at step `p`, same layout.
    pub summed_start: Vec<u32>,
    pub summed: Vec<u32>,
    /// Largest front and factor sizes if no pivot is delayed (the frontal method's own estimate;
    /// delayed pivots can need more, and the factorisation then asks for it).
    pub max_front: usize,
    pub factor_reals: usize,
    pub factor_ints: usize,
    /// Multiply-adds of the factorisation without delays.
    pub flops: f64,
}

impl Analysis {
    /// Analyses the pattern of `nz` 1-based (row, column) pairs of a symmetric `n`×`n` matrix,
    /// taken from either triangle, duplicates allowed.
    pub fn new(n: usize, irn: &[i32], icn: &[i32]) -> Result<Analysis, PatternError> {
        if n == 0 || irn.len() != icn.len() || u32::try_from(n).is_err() {
            return Err(PatternError::BadSize);
        }
        let bad = irn
            .iter()
            .zip(icn)
            .filter(|&(&i, &j)| i < 1 || j < 1 || i as usize > n || j as usize > n)
            .count();
        if bad > 0 {
            return Err(PatternError::OutOfRange(bad));
        }
        let (adj_start, adj) = adjacency(n, irn, icn);
        let order = reverse_cuthill_mckee(n, &adj_start, &adj);
        let mut position = vec![0u32; n];
        for (p, &v) in order.iter().enumerate() {
            position[v as usize] = p as u32;
        }

        // Step at which each entry is assembled: when the later of its two variables enters.
        let step_of = |k: usize| {
            let (i, j) = (irn[k] as usize - 1, icn[k] as usize - 1);
            position[i].max(position[j]) as usize
        };
        let mut assembly_start = vec![0u32; n + 1];
        for k in 0..irn.len() {
            assembly_start[step_of(k) + 1] += 1;
        }
        for p in 0..n {
            assembly_start[p + 1] += assembly_start[p];
        }
        let mut fill = assembly_start.clone();
        let mut assembly = vec![(0u32, 0u32); irn.len()];
        for k in 0..irn.len() {
            let (i, j) = (irn[k] as usize - 1, icn[k] as usize - 1);
            let p = step_of(k);
            // The variable entering at step p is `order[p]`; the other one entered earlier.
            let other = if position[i] as usize == p { j } else { i };
            assembly[fill[p] as usize] = (k as u32, other as u32);
            fill[p] += 1;
        }

        // A variable is fully summed once its last neighbour has entered.
        let mut last = position.clone();
        for v in 0..n {
            for &w in &adj[adj_start[v] as usize..adj_start[v + 1] as usize] {
                last[v] = last[v].max(position[w as usize]);
            }
        }
        let mut summed_start = vec![0u32; n + 1];
        for v in 0..n {
            summed_start[last[v] as usize + 1] += 1;
        }
        for p in 0..n {
            summed_start[p + 1] += summed_start[p];
        }
        let mut fill = summed_start.clone();
        let mut summed = vec![0u32; n];
        for v in 0..n {
            let p = last[v] as usize;
            summed[fill[p] as usize] = v as u32;
            fill[p] += 1;
        }

        // Simulate the front without delays. A pivot's column holds its neighbours still in the
        // front; the structural fill is bounded by the front, which is what is stored.
        let (mut front, mut max_front, mut reals, mut ints, mut flops) = (0usize, 0, 0, 0, 0.0);
        for p in 0..n {
            front += 1;
            max_front = max_front.max(front);
            for _ in summed_start[p]..summed_start[p + 1] {
                let len = front - 1;
                reals += 1 + len;
                ints += super::frontal::RECORD_HEADER + len + 1;
                flops += (len * len) as f64;
                front -= 1;
            }
        }
        Ok(Analysis {
            n,
            irn: irn.to_vec(),
            icn: icn.to_vec(),
            order,
            assembly_start,
            assembly,
            summed_start,
            summed,
            max_front,
            factor_reals: reals,
            factor_ints: ints + super::frontal::HEADER,
            flops,
        })
    }
}

/// Off-diagonal adjacency (both directions, deduplicated) in compressed rows.
fn adjacency(n: usize, irn: &[i32], icn: &[i32]) -> (Vec<u32>, Vec<u32>) {
    let mut start = vec![0u32; n + 1];
    for (&i, &j) in irn.iter().zip(icn) {
        if i != j {
            start[i as usize] += 1;
            start[j as usize] += 1;
        }
    }
    for v in 0..n {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut adj = vec![0u32; start[n] as usize];
    for (&i, &j) in irn.iter().zip(icn) {
        if i != j {
            let (i, j) = (i as usize - 1, j as usize - 1);
            adj[fill[i] as usize] = j as u32;
            fill[i] += 1;
            adj[fill[j] as usize] = i as u32;
            fill[j] += 1;
        }
    }
    // Sort and deduplicate each row, compacting in place.
    let mut out = 0usize;
    let mut new_start = vec![0u32; n + 1];
    for v in 0..n {
        let (s, e) = (start[v] as usize, start[v + 1] as usize);
        adj[s..e].sort_unstable();
        let mut prev = u32::MAX;
        for k in s..e {
            if adj[k] != prev {
                prev = adj[k];
                adj[out] = prev;
                out += 1;
            }
        }
        new_start[v + 1] = out as u32;
    }
    adj.truncate(out);
    (new_start, adj)
}

/// Breadth-first search from `root` in Cuthill–McKee order (each vertex's unvisited
/// neighbours by increasing degree). Fills `out` with the visited vertices and returns where
/// the last level begins and the number of levels after the root's.
fn bfs(
    root: usize,
    start: &[u32],
    adj: &[u32],
    mark: &mut [u32],
    stamp: u32,
    out: &mut Vec<u32>,
) -> (usize, usize) {
    out.clear();
    mark[root] = stamp;
    out.push(root as u32);
    let (mut level_begin, mut depth) = (0, 0);
    let mut scratch: Vec<u32> = Vec::new();
    loop {
        let level_end = out.len();
        for k in level_begin..level_end {
            let v = out[k] as usize;
            scratch.clear();
            for &w in &adj[start[v] as usize..start[v + 1] as usize] {
                if mark[w as usize] != stamp {
                    mark[w as usize] = stamp;
                    scratch.push(w);
                }
            }
            scratch.sort_unstable_by_key(|&w| (start[w as usize + 1] - start[w as usize], w));
            out.extend_from_slice(&scratch);
        }
        if out.len() == level_end {
            return (level_begin, depth);
        }
        level_begin = level_end;
        depth += 1;
    }
}

/// Reverse Cuthill–McKee, component by component, each from a pseudo-peripheral vertex
/// (George and Liu's search: restart from a smallest-degree vertex of the last level while the
/// eccentricity grows).
fn reverse_cuthill_mckee(n: usize, start: &[u32], adj: &[u32]) -> Vec<u32> {
    let degree = |v: usize| start[v + 1] - start[v];
    let mut mark = vec![0u32; n];
    let mut stamp = 0u32;
    let mut order = Vec::with_capacity(n);
    let (mut levels, mut trial) = (Vec::new(), Vec::new());
    for seed in 0..n {
        if mark[seed] != 0 {
            continue;
        }
        stamp += 1;
        let (mut last_level, mut depth) = bfs(seed, start, adj, &mut mark, stamp, &mut levels);
        for _ in 0..8 {
            let candidate = levels[last_level..]
                .iter()
                .copied()
                .min_by_key(|&w| (degree(w as usize), w))
                .expect("a level is never empty") as usize;
            stamp += 1;
            let (trial_last, trial_depth) =
                bfs(candidate, start, adj, &mut mark, stamp, &mut trial);
            if trial_depth <= depth {
                break;
            }
            std::mem::swap(&mut levels, &mut trial);
            (last_level, depth) = (trial_last, trial_depth);
        }
        // Marks stay non-zero for the whole component, so later seeds skip it.
        order.extend(levels.iter().rev().copied());
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tridiagonal pattern given from the upper triangle with a duplicate.
    #[test]
    fn chain_pattern_has_a_front_of_two() {
        let n = 6;
        let mut irn = vec![];
        let mut icn = vec![];
        for i in 1..=n as i32 {
            irn.push(i);
            icn.push(i);
            if i < n as i32 {
                irn.push(i);
                icn.push(i + 1);
            }
        }
        irn.push(3);
        icn.push(3);
        let a = Analysis::new(n, &irn, &icn).unwrap();
        assert_eq!(a.max_front, 2);
        let mut seen = a.order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..n as u32).collect::<Vec<_>>());
        assert_eq!(a.assembly.len(), irn.len());
        assert_eq!(a.summed.len(), n);
    }

    #[test]
    fn out_of_range_entries_are_refused() {
        assert_eq!(
            Analysis::new(2, &[1, 3], &[1, 1]).unwrap_err(),
            PatternError::OutOfRange(1)
        );
        assert_eq!(
            Analysis::new(0, &[], &[]).unwrap_err(),
            PatternError::BadSize
        );
    }
}
