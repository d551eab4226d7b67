//! Depth metrics over pixels with valid ground truth: MAE, RMSE, AbsRel, delta < 1.25 and coverage.
//! A prediction of 0, negative or non-finite is "not covered": it counts against coverage only.

use super::classes::PixelClass;
use crate::{Error, Result};

/// Running sums, so that metrics over many frames are pixel-weighted (sum first, divide once).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MetricSums {
    /// Pixels with valid ground truth (> 0 and finite).
    pub valid_gt: u64,
    /// Of those, pixels with a prediction.
    pub covered: u64,
    pub sum_abs: f64,
    pub sum_sq: f64,
    pub sum_abs_rel: f64,
    /// Covered pixels with `max(pred/gt, gt/pred) < 1.25`.
    pub delta1: u64,
    /// Per [`PixelClass`] (in [`PixelClass::ALL`] order), over the classified images.
    pub classes: [ClassSums; 4],
    /// Images accumulated, and how many of them came with pixel classes.
    pub images: u64,
    pub classified_images: u64,
}

/// The running sums of one pixel class.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClassSums {
    pub valid_gt: u64,
    pub covered: u64,
    pub sum_abs: f64,
}

pub use crate::keyframe::is_valid_depth;

impl MetricSums {
    /// Adds one image's pixels (`prediction` and `ground_truth` of equal length, metres).
    pub fn accumulate(&mut self, prediction: &[f32], ground_truth: &[f32]) -> Result<()> {
        self.accumulate_image(prediction, ground_truth, None)
    }

    /// [`MetricSums::accumulate`] with each pixel's class ([`super::classes::classify`]), so that
    /// the metrics carry the per-class MAE.
    pub fn accumulate_classified(&mut self, prediction: &[f32], ground_truth: &[f32], classes: &[PixelClass]) -> Result<()> {
        if classes.len() != ground_truth.len() {
            return Err(Error::invalid("metrics", format!("{} pixel classes for a ground truth of {} pixels", classes.len(), ground_truth.len())));
        }
        self.accumulate_image(prediction, ground_truth, Some(classes))
    }

    fn accumulate_image(&mut self, prediction: &[f32], ground_truth: &[f32], classes: Option<&[PixelClass]>) -> Result<()> {
        if prediction.len() != ground_truth.len() {
            return Err(Error::invalid("metrics", format!("prediction has {} pixels, ground truth {}", prediction.len(), ground_truth.len())));
        }
        self.images += 1;
        if classes.is_some() {
            self.classified_images += 1;
        }
        for (i, (p, g)) in prediction.iter().zip(ground_truth).enumerate() {
            if !is_valid_depth(*g) {
                continue;
            }
            let class = classes.map(|c| &mut self.classes[c[i].index()]);
            self.valid_gt += 1;
            let covered = is_valid_depth(*p);
            let e = (*p as f64 - *g as f64).abs();
            if let Some(class) = class {
                class.valid_gt += 1;
                if covered {
                    class.covered += 1;
                    class.sum_abs += e;
                }
            }
            if !covered {
                continue;
            }
            let (p, g) = (*p as f64, *g as f64);
            self.covered += 1;
            self.sum_abs += e;
            self.sum_sq += e * e;
            self.sum_abs_rel += e / g;
            if (p / g).max(g / p) < 1.25 {
                self.delta1 += 1;
            }
        }
        Ok(())
    }

    /// Adds another set of sums.
    pub fn add(&mut self, other: &MetricSums) {
        self.valid_gt += other.valid_gt;
        self.covered += other.covered;
        self.sum_abs += other.sum_abs;
        self.sum_sq += other.sum_sq;
        self.sum_abs_rel += other.sum_abs_rel;
        self.delta1 += other.delta1;
        for (c, o) in self.classes.iter_mut().zip(&other.classes) {
            c.valid_gt += o.valid_gt;
            c.covered += o.covered;
            c.sum_abs += o.sum_abs;
        }
        self.images += other.images;
        self.classified_images += other.classified_images;
    }

    /// The metrics; error metrics are NaN where nothing is covered.
    pub fn metrics(&self) -> DepthMetrics {
        let n = self.covered as f64;
        let div = |x: f64| if self.covered > 0 { x / n } else { f64::NAN };
        DepthMetrics {
            mae: div(self.sum_abs),
            rmse: div(self.sum_sq).sqrt(),
            absrel: div(self.sum_abs_rel),
            delta1: div(self.delta1 as f64),
            coverage: if self.valid_gt > 0 { n / self.valid_gt as f64 } else { f64::NAN },
            covered_pixels: self.covered,
            valid_pixels: self.valid_gt,
            // Only when every image was classified: classes over a subset would mislead.
            classes: (self.images > 0 && self.classified_images == self.images).then(|| {
                self.classes.map(|c| ClassMetrics { mae: (c.covered > 0).then(|| c.sum_abs / c.covered as f64), pixels: c.valid_gt, covered_pixels: c.covered })
            }),
        }
    }
}

/// Depth metrics (metres; delta1 and coverage as fractions in [0, 1]).
// Serialised by serde_json, which writes NaN (no covered pixel) as null.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct DepthMetrics {
    /// Mean |pred - gt| over covered pixels.
    pub mae: f64,
    /// sqrt(mean (pred - gt)^2) over covered pixels.
    pub rmse: f64,
    /// Mean |pred - gt| / gt over covered pixels.
    pub absrel: f64,
    /// Share of covered pixels with max(pred/gt, gt/pred) < 1.25.
    pub delta1: f64,
    /// Covered pixels / pixels with valid ground truth.
    pub coverage: f64,
    pub covered_pixels: u64,
    pub valid_pixels: u64,
    /// MAE per [`PixelClass`] (in [`PixelClass::ALL`] order), when every image came with classes.
    #[serde(skip_serializing_if = "Option::is_none", serialize_with = "classes_by_name")]
    pub classes: Option<[ClassMetrics; 4]>,
}

/// The metrics of one pixel class.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ClassMetrics {
    /// Mean |pred - gt| over the class's covered pixels (m); `None` when none is covered.
    pub mae: Option<f64>,
    /// The class's pixels with valid ground truth.
    pub pixels: u64,
    pub covered_pixels: u64,
}

impl DepthMetrics {
    /// The metrics of one class, when classified.
    pub fn class(&self, class: PixelClass) -> Option<&ClassMetrics> {
        self.classes.as_ref().map(|c| &c[class.index()])
    }

    /// The JSON object of DESIGN.md (`mae`, `rmse`, `absrel`, `delta1`, `coverage`; NaN as null) plus
    /// the pixel counts and, when classified, `classes` by name.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("metrics serialise")
    }
}

/// `classes` as an object keyed by [`PixelClass::name`].
fn classes_by_name<S: serde::Serializer>(classes: &Option<[ClassMetrics; 4]>, s: S) -> std::result::Result<S::Ok, S::Error> {
    let classes = classes.as_ref().expect("skipped when None");
    s.collect_map(PixelClass::ALL.iter().map(|c| c.name()).zip(classes))
}

/// Metrics of one prediction against one ground truth.
pub fn depth_metrics(prediction: &[f32], ground_truth: &[f32]) -> Result<DepthMetrics> {
    let mut s = MetricSums::default();
    s.accumulate(prediction, ground_truth)?;
    Ok(s.metrics())
}
