//! Minimum-cost assignment (the Hungarian method, in its shortest augmenting
//! path form with row and column potentials; O(n^2 m) for n <= m).
//!
//! Written here rather than taken from a crate because the tracker and the
//! metrics need f64 costs on rectangular matrices, and the crates at hand take
//! integer or `Ord` weights on square ones.

/// Solves the rectangular assignment problem on a row-major `rows x cols`
/// cost matrix: returns `min(rows, cols)` pairs `(row, col)`, sorted by row,
/// whose total cost is minimal. Non-finite costs are treated as a cost larger
/// than any assignment of finite ones, so callers can mark forbidden pairs
/// with infinity and filter them out of the result.
pub fn solve(cost: &[f64], rows: usize, cols: usize) -> Vec<(usize, usize)> {
    assert_eq!(cost.len(), rows * cols, "cost matrix is not rows x cols");
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    // Forbidden pairs become one value above the sum of all finite magnitudes.
    let finite_sum: f64 = cost.iter().filter(|c| c.is_finite()).map(|c| c.abs()).sum();
    let big = 2.0 * finite_sum + 1.0;
    let at = |r: usize, c: usize| {
        let v = cost[r * cols + c];
        if v.is_finite() {
            v
        } else {
            big
        }
    };
    if rows <= cols {
        solve_wide(rows, cols, at)
    } else {
        let mut pairs: Vec<(usize, usize)> = solve_wide(cols, rows, |r, c| at(c, r))
            .into_iter()
            .map(|(c, r)| (r, c))
            .collect();
        pairs.sort_unstable();
        pairs
    }
}

/// n <= m. Rows are added one at a time; each addition finds a shortest
/// augmenting path in reduced costs (Dijkstra over columns) and updates the
/// potentials so that reduced costs stay non-negative.
fn solve_wide(n: usize, m: usize, a: impl Fn(usize, usize) -> f64) -> Vec<(usize, usize)> {
    // 1-based internally; column 0 and row 0 are the virtual start.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut p = vec![0usize; m + 1]; // p[j]: row matched to column j (0 = none)
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if used[j] {
                    continue;
                }
                let cur = a(i0 - 1, j - 1) - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if j1 == 0 || minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        // Flip the augmenting path back to the start.
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = (1..=m)
        .filter(|&j| p[j] != 0)
        .map(|j| (p[j] - 1, j - 1))
        .collect();
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute(cost: &[f64], rows: usize, cols: usize) -> f64 {
        // Best over all injective maps from the smaller side.
        fn rec(
            cost: &[f64],
            rows: usize,
            cols: usize,
            r: usize,
            used: &mut Vec<bool>,
            acc: f64,
        ) -> f64 {
            if r == rows {
                return acc;
            }
            let mut best = f64::INFINITY;
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    best = best.min(rec(cost, rows, cols, r + 1, used, acc + cost[r * cols + c]));
                    used[c] = false;
                }
            }
            best
        }
        if rows <= cols {
            rec(cost, rows, cols, 0, &mut vec![false; cols], 0.0)
        } else {
            let t: Vec<f64> = (0..cols * rows)
                .map(|k| cost[(k % rows) * cols + k / rows])
                .collect();
            rec(&t, cols, rows, 0, &mut vec![false; rows], 0.0)
        }
    }

    #[test]
    fn matches_brute_force_on_random_rectangles() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..300 {
            let rows = rng.gen_range(1..=6);
            let cols = rng.gen_range(1..=6);
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    // Many ties on purpose: the tracker's costs often tie.
                    if rng.gen_bool(0.3) {
                        1.0
                    } else {
                        rng.gen_range(-5.0..5.0)
                    }
                })
                .collect();
            let pairs = solve(&cost, rows, cols);
            assert_eq!(pairs.len(), rows.min(cols));
            let mut rs: Vec<_> = pairs.iter().map(|p| p.0).collect();
            let mut cs: Vec<_> = pairs.iter().map(|p| p.1).collect();
            rs.dedup();
            cs.sort_unstable();
            cs.dedup();
            assert_eq!(rs.len(), pairs.len());
            assert_eq!(cs.len(), pairs.len());
            let total: f64 = pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum();
            let best = brute(&cost, rows, cols);
            assert!((total - best).abs() < 1e-9, "{total} vs {best}");
        }
    }

    #[test]
    fn infinite_costs_are_avoided_when_possible() {
        let inf = f64::INFINITY;
        let cost = [inf, 1.0, 2.0, inf];
        assert_eq!(solve(&cost, 2, 2), vec![(0, 1), (1, 0)]);
        let cost = [inf, f64::NAN];
        assert_eq!(solve(&cost, 1, 2).len(), 1);
    }
}
