//! The one statistic every success table of the task needs.

/// Wilson score interval for `successes` of `n` trials at 95% (z = 1.959964, the normal's 97.5th percentile):
/// `[lo, hi]`, with `[0, 1]` for no trials.
pub fn wilson_interval(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n, z) = (successes as f64, n as f64, 1.959_963_984_540_054_f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let center = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // At 0 (or n) successes the bound is 0 (or 1) exactly; the formula leaves a rounding error there.
    let lo = if successes == 0 { 0.0 } else { (center - half).max(0.0) };
    let hi = if successes as f64 == n { 1.0 } else { (center + half).min(1.0) };
    [lo, hi]
}
