//! Statistics for the unit tests' Monte Carlo checks: a mean's bound is
//! derived from the samples and a stated false-alarm rate, never set by
//! hand.

/// The two-sided normal quantile of `alpha`: `z` with `P(|Z| > z) =
/// alpha`, by bisection on `erfc(z / sqrt 2) = alpha`.
pub fn z_two_sided(alpha: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 40.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if libm::erfc(mid / std::f64::consts::SQRT_2) > alpha {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// The mean of `x` and its standard error (from the sample variance).
pub fn mean_and_error(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bisection gives the tables' quantiles.
    #[test]
    fn normal_quantiles_match_tables() {
        for (alpha, z) in [(0.05, 1.959_964), (1e-3, 3.290_527), (5e-4, 3.480_756)] {
            assert!((z_two_sided(alpha) - z).abs() < 1e-5, "{alpha}");
        }
    }

    #[test]
    fn mean_and_error_of_a_known_sample() {
        let (m, e) = mean_and_error(&[1.0, 2.0, 3.0, 4.0]);
        // Sample variance 5/3, over 4 samples.
        assert_eq!(m, 2.5);
        assert!((e - (5.0_f64 / 12.0).sqrt()).abs() < 1e-15);
    }
}
