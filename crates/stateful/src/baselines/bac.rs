//! BAC — block-wise adaptive caching (Ji et al. 2025, "Block-wise Adaptive Caching for
//! Accelerating Diffusion Policy", ICLR 2026), as a mode of the engine, with the DiT layer as
//! the block.
//!
//! At step i a layer ℓ whose update set U_ℓ holds i is computed and its residual
//! `R_ℓ = h_{ℓ+1} − h_ℓ` cached; any other step reuses it: `h_{ℓ+1} = h_ℓ + R_ℓ`. Step 0 is in
//! every U_ℓ (the cache is reset each replan).
//!
//! **Adaptive Caching Scheduler** ([`adaptive_schedule`]): with `s_ℓ(i, j)` the mean cosine
//! similarity of layer ℓ's residuals at steps i and j (calibration replans), choose k updates
//! `0 = c_1 < … < c_k` maximizing `Σ_m φ(c_m, c_{m+1})`, `φ(i, j) = Σ_{i<t<j} s(i, t)` (the
//! similarity of each skipped step to the cache it uses), `c_{k+1} = n`; by dynamic programming.
//!
//! **Bubbling Union** ([`bubbling_union`]): the `K` layers of largest volatility (mean pairwise
//! L1 distance of their residuals over the steps) also update wherever any later layer does,
//! so that their caching error does not reach the layers after them.

use serde::{Deserialize, Serialize};

/// One branch's schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BacBranch {
    pub name: String,
    /// Whether the branch's layers are cached (Fast-WAM: the video branch only).
    pub cached: bool,
    /// U_ℓ per layer (stages, 0 first); empty: `updates` stages spread evenly
    /// ([`uniform_schedule`]) for every layer.
    #[serde(default)]
    pub schedule: Vec<Vec<usize>>,
}

/// `[profile.baselines.bac]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BacProfile {
    /// k: updates per layer and replan (the calibration's budget; step 0 included).
    pub updates: usize,
    /// K: layers the Bubbling Union extends (the calibration's).
    pub bubbling: usize,
    pub branch: Vec<BacBranch>,
}

/// `k` update stages of `n`, evenly spread: `⌊m·n/k⌋` for `m = 0..k`.
pub fn uniform_schedule(stages: usize, updates: usize) -> Vec<usize> {
    let k = updates.clamp(1, stages.max(1));
    (0..k).map(|m| m * stages / k).collect()
}

/// The layers × stages update table of a branch: the profile's schedule, or the uniform one.
pub fn update_table(branch: &BacBranch, layers: usize, stages: usize, updates: usize) -> Vec<Vec<bool>> {
    (0..layers)
        .map(|l| {
            let steps = match branch.schedule.get(l) {
                Some(s) if !branch.schedule.is_empty() => s.clone(),
                _ => uniform_schedule(stages, updates),
            };
            (0..stages).map(|i| !branch.cached || steps.contains(&i)).collect()
        })
        .collect()
}

/// The ACS update set of one layer from its step-similarity matrix `sim` (n × n), `k` updates
/// with step 0 among them (module docs).
pub fn adaptive_schedule(sim: &[Vec<f64>], updates: usize) -> Vec<usize> {
    let n = sim.len();
    let k = updates.clamp(1, n.max(1));
    if n == 0 {
        return Vec::new();
    }
    // φ(i, j): the cache of step i serving steps i+1 .. j−1
    let phi = |i: usize, j: usize| -> f64 { (i + 1..j).map(|t| sim[i][t]).sum() };
    // best[m][j]: best score of the segments before update m, which sits at step j
    let mut best = vec![vec![f64::NEG_INFINITY; n]; k];
    let mut parent = vec![vec![0usize; n]; k];
    best[0][0] = 0.0;
    for m in 1..k {
        for j in m..n {
            for i in (m - 1)..j {
                let v = best[m - 1][i] + phi(i, j);
                if v > best[m][j] {
                    best[m][j] = v;
                    parent[m][j] = i;
                }
            }
        }
    }
    let last = (k - 1..n).max_by(|&a, &b| (best[k - 1][a] + phi(a, n)).total_cmp(&(best[k - 1][b] + phi(b, n))));
    let mut steps = vec![last.unwrap_or(0)];
    for m in (1..k).rev() {
        let j = *steps.last().unwrap_or(&0);
        steps.push(parent[m][j]);
    }
    steps.reverse();
    steps
}

/// The Bubbling Union: the `top` layers of largest `volatility` take the union of their own
/// update steps and those of every later layer.
pub fn bubbling_union(schedules: &[Vec<usize>], volatility: &[f64], top: usize) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..schedules.len()).collect();
    order.sort_by(|&a, &b| volatility[b].total_cmp(&volatility[a]).then(a.cmp(&b)));
    let mut out = schedules.to_vec();
    for &l in order.iter().take(top) {
        let mut union: Vec<usize> = schedules[l..].iter().flatten().copied().collect();
        union.sort_unstable();
        union.dedup();
        out[l] = union;
    }
    out
}

/// Calibration statistics of one branch: per layer, the sums of the step-similarity matrices
/// and of the volatility over the calibration replans.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Calibration {
    pub replans: usize,
    /// `[layer][i][j]` Σ cos(R_ℓ(i), R_ℓ(j)).
    pub similarity: Vec<Vec<Vec<f64>>>,
    /// `[layer]` Σ mean_{i,j} ‖R_ℓ(i) − R_ℓ(j)‖₁ / elements.
    pub volatility: Vec<f64>,
}

impl Calibration {
    /// Adds one replan's residuals `[layer][step]` (flattened values).
    pub fn add(&mut self, residuals: &[Vec<Vec<f32>>]) {
        if self.similarity.is_empty() {
            self.similarity = residuals.iter().map(|r| vec![vec![0.0; r.len()]; r.len()]).collect();
            self.volatility = vec![0.0; residuals.len()];
        }
        for (l, steps) in residuals.iter().enumerate() {
            let n = steps.len();
            let mut l1 = 0.0;
            for i in 0..n {
                for j in 0..n {
                    let (a, b) = (&steps[i], &steps[j]);
                    let (mut dot, mut na, mut nb, mut d) = (0f64, 0f64, 0f64, 0f64);
                    for (x, y) in a.iter().zip(b) {
                        let (x, y) = (f64::from(*x), f64::from(*y));
                        dot += x * y;
                        na += x * x;
                        nb += y * y;
                        d += (x - y).abs();
                    }
                    self.similarity[l][i][j] += dot / (na.sqrt() * nb.sqrt() + 1e-12);
                    l1 += d / a.len().max(1) as f64;
                }
            }
            self.volatility[l] += l1 / (n * n).max(1) as f64;
        }
        self.replans += 1;
    }

    /// ACS with `updates` per layer, then the Bubbling Union over the `bubbling` most volatile
    /// layers: U_ℓ for every layer.
    pub fn schedule(&self, updates: usize, bubbling: usize) -> Vec<Vec<usize>> {
        let r = self.replans.max(1) as f64;
        let acs: Vec<Vec<usize>> = self
            .similarity
            .iter()
            .map(|m| {
                adaptive_schedule(&m.iter().map(|row| row.iter().map(|v| v / r).collect()).collect::<Vec<_>>(), updates)
            })
            .collect();
        bubbling_union(&acs, &self.volatility, bubbling)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_updates_start_at_zero() {
        assert_eq!(uniform_schedule(5, 3), vec![0, 1, 3]);
        assert_eq!(uniform_schedule(10, 5), vec![0, 2, 4, 6, 8]);
        assert_eq!(uniform_schedule(4, 9), vec![0, 1, 2, 3]);
    }

    /// A similarity that drops after step 2: the best 2 updates are 0 and 3.
    #[test]
    fn acs_updates_where_similarity_breaks() {
        let n = 6;
        let sim: Vec<Vec<f64>> =
            (0..n).map(|i| (0..n).map(|j| if (i < 3) == (j < 3) { 1.0 } else { 0.1 }).collect()).collect();
        assert_eq!(adaptive_schedule(&sim, 2), vec![0, 3]);
        // with every step as similar, one update of k = 1 is step 0
        assert_eq!(adaptive_schedule(&vec![vec![1.0; 4]; 4], 1), vec![0]);
        assert_eq!(adaptive_schedule(&sim, 6), vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn bubbling_union_joins_the_later_layers_updates() {
        let s = vec![vec![0, 2], vec![0, 3], vec![0, 1]];
        // layer 1 is the most volatile: it also updates where layer 2 does
        assert_eq!(bubbling_union(&s, &[0.1, 0.9, 0.5], 1), vec![vec![0, 2], vec![0, 1, 3], vec![0, 1]]);
        assert_eq!(bubbling_union(&s, &[0.1, 0.9, 0.5], 0), s);
    }

    #[test]
    fn calibration_accumulates_means() {
        let mut c = Calibration::default();
        // one layer, two steps with orthogonal residuals
        c.add(&[vec![vec![1.0, 0.0], vec![0.0, 1.0]]]);
        c.add(&[vec![vec![1.0, 0.0], vec![0.0, 1.0]]]);
        assert_eq!(c.replans, 2);
        assert!((c.similarity[0][0][0] - 2.0).abs() < 1e-9 && c.similarity[0][0][1].abs() < 1e-9);
        // L1 between the two steps: 2 over 2 elements = 1, for 2 of the 4 pairs: 0.5 per replan
        assert!((c.volatility[0] - 1.0).abs() < 1e-9, "{:?}", c.volatility);
        assert_eq!(c.schedule(1, 0), vec![vec![0]]);
    }
}
