//! Latency summaries.

/// Percentile `p` (0..=100) of `values` by nearest rank; sorts in place.
/// `None` for no values.
pub fn percentile(values: &mut [u64], p: f64) -> Option<u64> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable();
    let rank = ((p / 100.0) * values.len() as f64).ceil() as usize;
    values.get(rank.clamp(1, values.len()) - 1).copied()
}

/// Nanoseconds as microseconds with one decimal, for printing.
pub fn micros(nanos: u64) -> String {
    format!("{:.1}", nanos as f64 / 1000.0)
}

#[cfg(test)]
mod tests {
    #[test]
    fn nearest_rank() {
        let mut v: Vec<u64> = (1..=100).rev().collect();
        assert_eq!(super::percentile(&mut v, 50.0), Some(50));
        assert_eq!(super::percentile(&mut v, 99.0), Some(99));
        assert_eq!(super::percentile(&mut v, 100.0), Some(100));
        assert_eq!(super::percentile(&mut [], 50.0), None);
    }
}
