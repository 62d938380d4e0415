//! The paper's loss weights (Section III-E, Fig. 5): per-layer histograms of the label values
//! over the training split in `N` bins, and `w = clip((F̄ · N)⁻¹, 0.2, 5)` per bin, where `F̄` is
//! the bin's normalised frequency. A uniform distribution gives weight 1 everywhere; rare values
//! (hazards, steep elevations) weigh up to 5x, the dominant "traversable" bin as little as 0.2.

use serde::{Deserialize, Serialize};

use super::DatasetError;

/// Smallest weight (paper: 0.2).
pub const MIN_WEIGHT: f64 = 0.2;
/// Largest weight (paper: 5).
pub const MAX_WEIGHT: f64 = 5.0;

/// One layer's histogram and weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightHistogram {
    /// Lower edge of the first bin.
    pub min: f64,
    /// Upper edge of the last bin.
    pub max: f64,
    /// Cells counted per bin.
    pub counts: Vec<u64>,
    /// Normalised frequency per bin (sums to 1 over a non-empty histogram).
    pub frequency: Vec<f64>,
    /// Loss weight per bin.
    pub weights: Vec<f64>,
}

impl WeightHistogram {
    /// An empty histogram of `bins` equal bins over `[min, max]`.
    pub fn new(min: f64, max: f64, bins: usize) -> Result<Self, DatasetError> {
        if bins == 0 || !(min.is_finite() && max.is_finite() && max > min) {
            return Err(DatasetError::Config(format!(
                "histogram needs at least one bin over a finite, non-empty range (got {bins} bins over [{min}, {max}])"
            )));
        }
        Ok(Self {
            min,
            max,
            counts: vec![0; bins],
            frequency: vec![0.0; bins],
            weights: vec![1.0; bins],
        })
    }

    /// The bin of a value (values outside the range go to the end bins); `None` for NaN.
    pub fn bin_of(&self, v: f64) -> Option<usize> {
        if v.is_nan() {
            return None;
        }
        let n = self.counts.len();
        let b = ((v - self.min) / (self.max - self.min) * n as f64).floor();
        Some((b.max(0.0) as usize).min(n - 1))
    }

    /// Counts a value (NaN is ignored).
    pub fn add(&mut self, v: f64) {
        if let Some(b) = self.bin_of(v) {
            self.counts[b] += 1;
        }
    }

    /// Adds another histogram's counts (same bins).
    pub fn merge(&mut self, o: &WeightHistogram) -> Result<(), DatasetError> {
        if (o.min, o.max, o.counts.len()) != (self.min, self.max, self.counts.len()) {
            return Err(DatasetError::Config(
                "histograms with different bins".into(),
            ));
        }
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        Ok(())
    }

    /// Recomputes the frequencies and weights from the counts (paper Section III-E):
    /// `w = clip((F̄ · N)⁻¹, 0.2, 5)`; an empty bin gets the largest weight (its inverse
    /// frequency is infinite), an empty histogram weight 1 everywhere.
    pub fn finish(&mut self) {
        let total: u64 = self.counts.iter().sum();
        let n = self.counts.len() as f64;
        for (i, &c) in self.counts.iter().enumerate() {
            if total == 0 {
                self.frequency[i] = 0.0;
                self.weights[i] = 1.0;
                continue;
            }
            let f = c as f64 / total as f64;
            self.frequency[i] = f;
            self.weights[i] = if c == 0 {
                MAX_WEIGHT
            } else {
                (1.0 / (f * n)).clamp(MIN_WEIGHT, MAX_WEIGHT)
            };
        }
    }

    /// The weight of a value.
    pub fn weight(&self, v: f64) -> Option<f64> {
        self.bin_of(v).map(|b| self.weights[b])
    }
}

/// The loss weights stored with a snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Traversability label (risk in [0, 1]) over the labelled cells.
    pub traversability: WeightHistogram,
    /// Normalised elevation label (`clip(0.05 · e, −1, 1)`, paper Section III-D) over the
    /// labelled cells.
    pub elevation: WeightHistogram,
}

impl LossWeights {
    /// Empty histograms of `bins` bins: traversability over [0, 1], normalised elevation over
    /// [−1, 1].
    pub fn new(bins: usize) -> Result<Self, DatasetError> {
        Ok(Self {
            traversability: WeightHistogram::new(0.0, 1.0, bins)?,
            elevation: WeightHistogram::new(-1.0, 1.0, bins)?,
        })
    }

    /// Counts one label: the elevation of the cells with a label elevation (the cells
    /// Algorithm 1 labelled), the traversability of those of them whose label reliability is at
    /// least `confidence_threshold` (below it the label is the fusion's default, not a
    /// measurement, and the training job does not supervise it either).
    pub fn add_label(
        &mut self,
        elevation: &[f32],
        traversability: &[f32],
        reliability: &[f32],
        confidence_threshold: f32,
    ) {
        for ((e, t), r) in elevation.iter().zip(traversability).zip(reliability) {
            if e.is_nan() {
                continue;
            }
            self.elevation
                .add(f64::from(super::normalise_elevation(*e)));
            if *r >= confidence_threshold {
                self.traversability.add(f64::from(*t));
            }
        }
    }

    /// Finishes both histograms.
    pub fn finish(&mut self) {
        self.traversability.finish();
        self.elevation.finish();
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn weights_follow_the_clipped_inverse_normalised_frequency() {
        let mut h = WeightHistogram::new(0.0, 1.0, 4).unwrap();
        // 70 % in bin 0, 20 % in bin 1, 10 % in bin 2, none in bin 3.
        for _ in 0..70 {
            h.add(0.1);
        }
        for _ in 0..20 {
            h.add(0.3);
        }
        for _ in 0..10 {
            h.add(0.6);
        }
        h.add(f64::NAN);
        h.finish();
        assert_eq!(h.counts, vec![70, 20, 10, 0]);
        assert!((h.frequency[0] - 0.7).abs() < 1e-12);
        // 1 / (0.7 · 4) = 0.357, 1 / (0.2 · 4) = 1.25, 1 / (0.1 · 4) = 2.5, empty → 5.
        assert!((h.weights[0] - 1.0 / 2.8).abs() < 1e-12);
        assert!((h.weights[1] - 1.25).abs() < 1e-12);
        assert!((h.weights[2] - 2.5).abs() < 1e-12);
        assert_eq!(h.weights[3], 5.0);
        assert_eq!(h.weight(1.0), Some(5.0));
        assert_eq!(h.weight(-3.0), Some(h.weights[0]));
    }

    #[test]
    fn weights_clip_at_both_ends_and_uniform_gives_one() {
        let mut h = WeightHistogram::new(0.0, 1.0, 10).unwrap();
        for _ in 0..999 {
            h.add(0.0);
        }
        h.add(0.95);
        h.finish();
        assert_eq!(h.weights[0], MIN_WEIGHT);
        assert_eq!(h.weights[9], MAX_WEIGHT);
        let mut u = WeightHistogram::new(-1.0, 1.0, 5).unwrap();
        for i in 0..5 {
            u.add(-0.8 + 0.4 * f64::from(i));
        }
        u.finish();
        assert!(u.weights.iter().all(|w| (w - 1.0).abs() < 1e-12));
        assert!(WeightHistogram::new(0.0, 0.0, 3).is_err());
        assert!(WeightHistogram::new(0.0, 1.0, 0).is_err());
    }

    #[test]
    fn labels_count_only_labelled_cells_with_normalised_elevation() {
        let mut w = LossWeights::new(2).unwrap();
        w.add_label(
            &[f32::NAN, -2.0, 30.0, 1.0],
            &[0.9, 0.0, 1.0, 0.0],
            &[1.0, 0.6, 0.5, 0.4],
            0.5,
        );
        w.finish();
        // The fourth cell's reliability is below the threshold: its elevation counts, its
        // default traversability does not.
        assert_eq!(w.traversability.counts, vec![1, 1]);
        // −2 m → −0.1 (lower bin), 30 m → clipped to 1 and 1 m → 0.05 (upper bin).
        assert_eq!(w.elevation.counts, vec![1, 2]);
    }
}
