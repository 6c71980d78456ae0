//! The statistics the experiments report over seeds, in one place for the experiment runner and
//! the tools that re-evaluate recordings (`sysid`'s replay example).

/// Median of a slice (NaN-free input).
pub fn median(v: &[f64]) -> f64 {
    quantile(v, 0.5)
}

/// Linear-interpolated quantile; NaN for an empty slice.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

/// The q-quantile where failed seeds are infinitely bad (+inf or -inf): it is itself a failure
/// (infinite) when it lands on one, instead of an interpolation towards infinity.
pub fn quantile_with_failures(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let f = pos - lo as f64;
    if f == 0.0 || s[lo] == s[hi] {
        s[lo]
    } else if s[lo].is_infinite() || s[hi].is_infinite() {
        if f < 0.5 { s[lo] } else { s[hi] }
    } else {
        s[lo] + (s[hi] - s[lo]) * f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(quantile(&[0.0, 10.0], 0.25), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn a_failure_is_the_worst_value_never_interpolated() {
        let v = [1.0, 2.0, 3.0, f64::INFINITY];
        assert_eq!(quantile_with_failures(&v, 0.5), 2.5);
        assert!(quantile_with_failures(&v, 0.9).is_infinite());
        assert!(quantile_with_failures(&[], 0.5).is_nan());
    }
}
