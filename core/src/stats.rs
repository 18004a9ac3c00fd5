//! Order statistics, defined once for the evaluation, the profiles, the reports, the bridge and the
//! benchmarks: a percentile by nearest rank.

/// The `q`-quantile (`q` in 0..=1) of the finite values of `v` by nearest rank: the sorted value at
/// index `round(q (n - 1))` (the median of an even count is the upper middle value). `None` when
/// `v` has no finite value.
pub fn percentile(v: &[f64], q: f64) -> Option<f64> {
    percentiles(v, [q]).map(|[p]| p)
}

/// Several [`percentile`]s of `v` from one sort.
pub fn percentiles<const N: usize>(v: &[f64], qs: [f64; N]) -> Option<[f64; N]> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let last = (s.len() - 1) as f64;
    Some(qs.map(|q| s[(last * q.clamp(0.0, 1.0)).round() as usize]))
}

/// The median ([`percentile`] at 0.5).
pub fn median(v: &[f64]) -> Option<f64> {
    percentile(v, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_on_sorted_finite_values() {
        assert_eq!(percentile(&[], 0.5), None);
        assert_eq!(percentile(&[f64::NAN], 0.5), None);
        let v = [5.0, 1.0, f64::NAN, 3.0, 2.0, 4.0];
        assert_eq!(median(&v), Some(3.0));
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 1.0), Some(5.0));
        assert_eq!(percentile(&v, 0.9), Some(5.0));
        // An even count: the upper middle value.
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(3.0));
        assert_eq!(percentile(&[1.0, 2.0], 2.0), Some(2.0), "q is clamped");
        assert_eq!(
            percentiles(&v, [0.0, 0.5, 1.0]),
            Some([1.0, 3.0, 5.0]),
            "one sort, the same values"
        );
    }
}
