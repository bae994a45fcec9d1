//! How rows are cut into bands for the pool's parallel tasks.

/// Rows per parallel task for `rows` rows: about four tasks per thread, in whole multiples of
/// four rows, so that the Winograd F(4x4, 3x3) tiles (rows `4i .. 4i + 4`) never straddle two
/// tasks and every row takes the same path, hence the same bits, at any thread count.
///
/// Of the band heights from that size down to half of it (still multiples of four), the one
/// whose busiest thread gets the fewest rows when the bands are dealt out evenly; ties keep the
/// taller band (fewer tasks, fewer band edges).
pub(super) fn band_rows(rows: usize, threads: usize) -> usize {
    let tallest = tallest_band_rows(rows, threads);
    if threads <= 1 {
        return tallest;
    }
    let mut best = (busiest_thread_rows(rows, tallest, threads), tallest);
    let mut band = tallest;
    while band >= 8 && (band - 4) * 2 >= tallest {
        band -= 4;
        let load = busiest_thread_rows(rows, band, threads);
        if load < best.0 {
            best = (load, band);
        }
    }
    best.1
}

/// The tallest band [`band_rows`] considers: about four bands per thread, rounded up to four rows.
fn tallest_band_rows(rows: usize, threads: usize) -> usize {
    rows.div_ceil(threads * 4).next_multiple_of(4).max(4)
}

/// Rows of the busiest of `threads` threads when `rows` rows are cut into bands of `band` rows
/// (the last one possibly shorter) and the bands are shared as evenly as whole bands allow.
fn busiest_thread_rows(rows: usize, band: usize, threads: usize) -> usize {
    if rows == 0 {
        return 0;
    }
    let bands = rows.div_ceil(band);
    let last = rows - (bands - 1) * band;
    if bands % threads == 1 {
        // One thread takes one band more than the others: the short one.
        (bands / threads) * band + last
    } else {
        bands.div_ceil(threads) * band
    }
}

#[cfg(test)]
mod tests {
    use super::{band_rows, busiest_thread_rows, tallest_band_rows};

    /// The busiest thread's rows under the best assignment of whole bands, by enumeration.
    fn busiest_by_enumeration(rows: usize, band: usize, threads: usize) -> usize {
        let bands = rows.div_ceil(band);
        let last = rows - (bands - 1) * band;
        let mut best = usize::MAX;
        // Full bands per thread (counts summing to bands - 1), the short band on thread `j`.
        let mut counts = vec![0usize; threads];
        loop {
            if counts.iter().sum::<usize>() == bands - 1 {
                for j in 0..threads {
                    let load = (0..threads)
                        .map(|i| counts[i] * band + if i == j { last } else { 0 })
                        .max()
                        .unwrap_or(0);
                    best = best.min(load);
                }
            }
            let mut i = 0;
            while i < threads && counts[i] == bands - 1 {
                counts[i] = 0;
                i += 1;
            }
            if i == threads {
                return best;
            }
            counts[i] += 1;
        }
    }

    #[test]
    fn busiest_thread_rows_is_the_best_even_deal() {
        for threads in 2..=3_usize {
            for band in [4, 8, 12, 20_usize] {
                for rows in 1..=(band * 9) {
                    assert_eq!(
                        busiest_thread_rows(rows, band, threads),
                        busiest_by_enumeration(rows, band, threads),
                        "{rows} rows, bands of {band}, {threads} threads"
                    );
                }
            }
        }
    }

    #[test]
    fn bands_are_multiples_of_four_and_share_rows_evenly() {
        assert_eq!(band_rows(0, 2), 4);
        for threads in 1..=4_usize {
            for rows in 1..=600_usize {
                let tallest = tallest_band_rows(rows, threads);
                let band = band_rows(rows, threads);
                assert_eq!(band % 4, 0, "{rows} rows, {threads} threads");
                assert!(band <= tallest && band * 2 >= tallest, "{rows}: {band}");
                assert!(
                    busiest_thread_rows(rows, band, threads)
                        <= busiest_thread_rows(rows, tallest, threads),
                    "{rows} rows, {threads} threads"
                );
            }
        }
        // The quarter grids of 1863x563 and 1552x469 (x1.5 and x1.25 of 1242x375) on 2 threads:
        // 141 rows in bands of 20 give one thread 80 rows and the other 61; bands of 12, 72 and 69.
        assert_eq!(band_rows(141, 2), 12);
        assert_eq!(busiest_thread_rows(141, 12, 2), 72);
        assert_eq!(band_rows(118, 2), 12);
        // 1242x375's quarter grid keeps its bands.
        assert_eq!(band_rows(94, 2), 12);
    }
}
