//! Paired comparison of two policies' successes on the same episodes (the same seeds and noise
//! in both): the 2 × 2 table, McNemar's exact test on its discordant episodes, the success
//! ratio with its 95 % interval, and Wilson intervals of each rate.

use serde::Serialize;

/// z of a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The 2 × 2 table of a baseline `a` and a policy `b` over the same episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Paired {
    /// Both succeeded.
    pub both: usize,
    /// Only the baseline succeeded: episodes `b` lost.
    pub lost: usize,
    /// Only `b` succeeded: episodes `b` won.
    pub won: usize,
    /// Neither succeeded.
    pub neither: usize,
}

/// A closed interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Paired {
    /// The table of `baseline[i]` against `other[i]`; `None` unless both cover the same number
    /// of episodes.
    pub fn new(baseline: &[bool], other: &[bool]) -> Option<Self> {
        if baseline.len() != other.len() {
            return None;
        }
        let mut t = Self { both: 0, lost: 0, won: 0, neither: 0 };
        for (&a, &b) in baseline.iter().zip(other) {
            match (a, b) {
                (true, true) => t.both += 1,
                (true, false) => t.lost += 1,
                (false, true) => t.won += 1,
                (false, false) => t.neither += 1,
            }
        }
        Some(t)
    }

    pub fn episodes(&self) -> usize {
        self.both + self.lost + self.won + self.neither
    }

    /// Successes of the baseline and of the other policy.
    pub fn successes(&self) -> (usize, usize) {
        (self.both + self.lost, self.both + self.won)
    }

    /// McNemar's exact two-sided p-value: `min(1, 2·P[X ≤ min(lost, won)])` for
    /// `X ~ Binomial(lost + won, ½)` (1 when no episode is discordant).
    pub fn mcnemar_p(&self) -> f64 {
        let n = self.lost + self.won;
        let k = self.lost.min(self.won);
        // P[X ≤ k] = Σ_{i ≤ k} C(n, i) / 2^n, summed in log space
        let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
        let tail: f64 = (0..=k).map(|i| (ln_choose(n, i) + ln_half_n).exp()).sum();
        (2.0 * tail).min(1.0)
    }

    /// The success ratio `R = p_b / p_a` (`None` when the baseline never succeeded).
    pub fn ratio(&self) -> Option<f64> {
        let (a, b) = self.successes();
        (a > 0).then(|| b as f64 / a as f64)
    }

    /// 95 % interval of the ratio of paired proportions (delta method on ln R):
    /// `Var(ln R) ≈ (lost + won) / ((both + lost)(both + won))`, `R·exp(±z·√Var)`.
    /// `None` when either policy never succeeded.
    pub fn ratio_interval(&self) -> Option<Interval> {
        let (a, b) = self.successes();
        if a == 0 || b == 0 {
            return None;
        }
        let r = b as f64 / a as f64;
        let half = Z95 * ((self.lost + self.won) as f64 / (a as f64 * b as f64)).sqrt();
        Some(Interval { lo: r * (-half).exp(), hi: r * half.exp() })
    }
}

/// Wilson's 95 % score interval of a rate with `successes` of `n`.
pub fn wilson(successes: usize, n: usize) -> Option<Interval> {
    if n == 0 || successes > n {
        return None;
    }
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    Some(Interval { lo: (centre - half).max(0.0), hi: (centre + half).min(1.0) })
}

/// `ln C(n, k)`.
fn ln_choose(n: usize, k: usize) -> f64 {
    (1..=k).map(|i| ((n - k + i) as f64).ln() - (i as f64).ln()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(both: usize, lost: usize, won: usize, neither: usize) -> Paired {
        Paired { both, lost, won, neither }
    }

    #[test]
    fn counts_each_cell() {
        let a = [true, true, false, false, true];
        let b = [true, false, true, false, false];
        assert_eq!(Paired::new(&a, &b), Some(table(1, 2, 1, 1)));
        assert_eq!(Paired::new(&a, &b[..4]), None);
    }

    #[test]
    fn mcnemar_matches_the_binomial_tail() {
        // 1 won, 6 lost: 2·(1 + 7)/128 = 0.125
        assert!((table(90, 6, 1, 3).mcnemar_p() - 0.125).abs() < 1e-12);
        // 0 of 10 discordant the other way: 2/1024
        assert!((table(5, 10, 0, 5).mcnemar_p() - 2.0 / 1024.0).abs() < 1e-12);
        assert_eq!(table(5, 3, 3, 5).mcnemar_p(), 1.0);
        assert_eq!(table(5, 0, 0, 5).mcnemar_p(), 1.0);
    }

    #[test]
    fn ratio_interval_brackets_the_ratio_and_narrows_with_agreement() {
        let t = table(170, 20, 10, 0);
        let (r, ci) = (t.ratio().unwrap(), t.ratio_interval().unwrap());
        assert!((r - 180.0 / 190.0).abs() < 1e-12);
        assert!(ci.lo < r && r < ci.hi);
        // fewer discordant episodes at the same rates: a narrower interval
        let tight = table(180, 10, 0, 10).ratio_interval().unwrap();
        assert!(tight.hi - tight.lo < ci.hi - ci.lo);
        assert_eq!(table(0, 0, 5, 5).ratio(), None);
        assert_eq!(table(0, 5, 0, 5).ratio_interval(), None);
    }

    #[test]
    fn wilson_known_value() {
        // 192/200: the Wilson interval is [0.92307, 0.97959]
        let w = wilson(192, 200).unwrap();
        assert!((w.lo - 0.92307).abs() < 1e-5 && (w.hi - 0.97959).abs() < 1e-5, "{w:?}");
        assert_eq!(wilson(0, 0), None);
        assert_eq!(wilson(3, 2), None);
        assert!(wilson(0, 10).unwrap().lo == 0.0);
    }
}
