//! Bounded-memory time series for plots: a run of any length is kept as at most
//! [`MAX_BUCKETS`] time buckets (mean, min, max), whose width doubles whenever the run outgrows
//! them, so a ten-minute 500 Hz run costs the same memory as a one-minute one.

/// Most buckets a series keeps (plots are ~1000 px wide).
pub const MAX_BUCKETS: usize = 2048;
/// Width of a bucket at the start, ns (one 500 Hz cycle: short runs are drawn sample by sample).
const INITIAL_WIDTH_NS: u64 = 2_000_000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bucket {
    pub count: u32,
    pub sum: f64,
    pub min: f64,
    pub max: f64,
}

impl Bucket {
    const EMPTY: Bucket = Bucket {
        count: 0,
        sum: 0.0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
    };

    fn add(&mut self, v: f64) {
        self.count += 1;
        self.sum += v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }

    fn merge(&mut self, o: &Bucket) {
        self.count += o.count;
        self.sum += o.sum;
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }

    pub fn mean(&self) -> f64 {
        self.sum / f64::from(self.count)
    }
}

/// One downsampled series; times are ns from the review's origin.
#[derive(Debug, Clone)]
pub struct Series {
    width_ns: u64,
    buckets: Vec<Bucket>,
}

impl Default for Series {
    fn default() -> Self {
        Series::new()
    }
}

impl Series {
    pub fn new() -> Series {
        Series {
            width_ns: INITIAL_WIDTH_NS,
            buckets: Vec::new(),
        }
    }

    /// Adds a sample; non-finite values are skipped (they leave a gap in the plot).
    pub fn push(&mut self, t_ns: u64, v: f64) {
        if !v.is_finite() {
            return;
        }
        let mut index = (t_ns / self.width_ns) as usize;
        while index >= MAX_BUCKETS {
            self.halve();
            index = (t_ns / self.width_ns) as usize;
        }
        if self.buckets.len() <= index {
            self.buckets.resize(index + 1, Bucket::EMPTY);
        }
        self.buckets[index].add(v);
    }

    /// Merges neighbouring buckets pairwise and doubles the width.
    fn halve(&mut self) {
        let merged: Vec<Bucket> = self
            .buckets
            .chunks(2)
            .map(|pair| {
                let mut b = pair[0];
                if let Some(o) = pair.get(1) {
                    b.merge(o);
                }
                b
            })
            .collect();
        self.buckets = merged;
        self.width_ns *= 2;
    }

    /// `(bucket centre in s, bucket)` for every non-empty bucket.
    pub fn points(&self) -> impl Iterator<Item = (f64, &Bucket)> + '_ {
        let w = self.width_ns as f64 * 1e-9;
        self.buckets
            .iter()
            .enumerate()
            .filter(|(_, b)| b.count > 0)
            .map(move |(i, b)| ((i as f64 + 0.5) * w, b))
    }

    pub fn is_empty(&self) -> bool {
        self.buckets.iter().all(|b| b.count == 0)
    }

    /// Smallest and largest value seen.
    pub fn range(&self) -> Option<(f64, f64)> {
        let (lo, hi) = self
            .buckets
            .iter()
            .filter(|b| b.count > 0)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), b| {
                (lo.min(b.min), hi.max(b.max))
            });
        (lo <= hi).then_some((lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_series_stays_bounded_and_keeps_mean_and_extremes() {
        let mut s = Series::new();
        let n = 300_000u64;
        for i in 0..n {
            let v = if i == 123_457 { 50.0 } else { (i % 10) as f64 };
            s.push(i * 2_000_000, v);
        }
        assert!(s.buckets.len() <= MAX_BUCKETS);
        assert!(s.buckets.len() > MAX_BUCKETS / 2);
        let total: u32 = s.buckets.iter().map(|b| b.count).sum();
        assert_eq!(u64::from(total), n);
        assert_eq!(s.range(), Some((0.0, 50.0)));
        let sum: f64 = s.buckets.iter().map(|b| b.sum).sum();
        let expect = (0..n)
            .map(|i| if i == 123_457 { 50.0 } else { (i % 10) as f64 })
            .sum::<f64>();
        assert!((sum - expect).abs() < 1e-6);
        let last = s.points().last().unwrap().0;
        assert!((last - 600.0).abs() < 1.0, "{last}");
    }

    #[test]
    fn non_finite_samples_are_gaps() {
        let mut s = Series::new();
        s.push(0, f64::NAN);
        assert!(s.is_empty());
        s.push(10_000_000, 1.0);
        assert_eq!(s.points().count(), 1);
    }
}
