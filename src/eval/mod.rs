//! Evaluation: depth metrics, classical baselines, and the dataset-level evaluation behind
//! `codemapping eval` (DESIGN.md, "Command line").
//!
//! Measured with [`evaluate_baselines`] on TUM fr1/rpy (all 694 frames, 256x192, seed 0), MAE in m:
//!
//! | points | noise | sparse | nearest | linear (depth) | linear (inverse depth) = `interp` |
//! |---|---|---|---|---|---|
//! | 1000 | paper | 0.0187 | 0.0838 | 0.0786 | 0.0741 |
//! | 500 | paper | 0.0168 | 0.1262 | 0.1183 | 0.1114 |
//! | 200 | paper | 0.0163 | 0.1800 | 0.1669 | 0.1619 |
//! | 1000 | none | 0 | 0.0747 | 0.0730 | 0.0685 |
//! | 500 | none | 0 | 0.1194 | 0.1142 | 0.1073 |
//! | 200 | none | 0 | 0.1753 | 0.1641 | 0.1592 |
//!
//! DESIGN.md's reference for linear fill with the noise rule is 0.084 / 0.124 / 0.175 m; inverse-depth
//! interpolation (exact on planes) is the strongest classical fill here and is reported as `interp`.

pub mod baselines;
pub mod classes;
/// The triangulation behind the linear fills (it lives beneath the runtime, in `keyframe`).
pub use crate::keyframe::delaunay;
pub mod metrics;
pub mod multiview;
pub mod network;
pub mod preview;
pub mod slam;

use crate::data::resize::{to_network_resolution, NETWORK_HEIGHT, NETWORK_WIDTH};
use crate::data::sparse_sim::{camera_centres, simulate_frame, NoiseMode, SimConfig};
use crate::data::{Dataset, Frame};
use crate::{Error, Result};

pub use baselines::{Baseline, SparsePoint, INTERP_BASELINE};
pub use classes::{classify, PixelClass};
pub use metrics::{depth_metrics, ClassMetrics, DepthMetrics, MetricSums};

/// Per-method metrics of one evaluation run, aggregated over frames pixel-weighted (all valid
/// ground-truth pixels of all frames count equally).
#[derive(Clone, Debug, PartialEq)]
pub struct EvalReport {
    /// Layout name: `tum` or `7scenes`.
    pub dataset: String,
    /// Folder name of the sequence.
    pub sequence: String,
    /// Frames evaluated.
    pub frames: usize,
    /// Where the sparse points come from: `"simulated"` (with `noise`) or `"slam:<format>"` (real
    /// SLAM keyframes; `noise` does not apply).
    pub points_source: String,
    pub noise: NoiseMode,
    /// Corners requested per frame.
    pub points: usize,
    /// Sparse points actually used, mean per frame.
    pub mean_points: f64,
    pub seed: u64,
    /// Evaluation resolution (256x192).
    pub width: u32,
    pub height: u32,
    /// `(name, metrics)`: `sparse`, `interp` (= [`INTERP_BASELINE`]), then every baseline by name.
    pub methods: Vec<(String, DepthMetrics)>,
    /// With `full`: what the windows' step control did, per level, level 0 first (empty otherwise).
    pub window_steps: Vec<multiview::LevelSteps>,
}

impl EvalReport {
    /// Metrics of a method by name.
    pub fn method(&self, name: &str) -> Option<&DepthMetrics> {
        self.methods.iter().find(|(n, _)| n == name).map(|(_, m)| m)
    }

    /// Adds (or replaces) a method's metrics, e.g. the network's, so that one report carries all.
    pub fn set_method(&mut self, name: &str, metrics: DepthMetrics) {
        match self.methods.iter_mut().find(|(n, _)| n == name) {
            Some(entry) => entry.1 = metrics,
            None => self.methods.push((name.to_string(), metrics)),
        }
    }

    /// The JSON of DESIGN.md: `{"dataset", "frames", "noise", "points", "methods": {NAME: {"mae",
    /// "rmse", "absrel", "delta1", "coverage", ...}}, ...}`.
    pub fn to_json(&self) -> serde_json::Value {
        let json = EvalReportJson {
            dataset: &self.dataset,
            sequence: &self.sequence,
            frames: self.frames,
            points_source: &self.points_source,
            noise: if self.points_source == "simulated" { self.noise.name() } else { "real" },
            points: self.points,
            mean_points: self.mean_points,
            seed: self.seed,
            resolution: [self.width, self.height],
            interp_method: INTERP_BASELINE.name(),
            methods: Methods(&self.methods),
        };
        serde_json::to_value(json).expect("a report serialises")
    }
}

/// [`EvalReport`] as DESIGN.md writes it.
#[derive(serde::Serialize)]
struct EvalReportJson<'a> {
    dataset: &'a str,
    sequence: &'a str,
    frames: usize,
    points_source: &'a str,
    noise: &'static str,
    points: usize,
    mean_points: f64,
    seed: u64,
    resolution: [u32; 2],
    interp_method: &'static str,
    methods: Methods<'a>,
}

/// The methods as an object keyed by name.
struct Methods<'a>(&'a [(String, DepthMetrics)]);

impl serde::Serialize for Methods<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(name, m)| (name, m)))
    }
}

/// The sparse points and ground truth of one frame at the network resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalInput {
    /// The frame resized to 256x192 (its depth is the ground truth).
    pub frame: Frame,
    pub points: Vec<SparsePoint>,
    /// The same points as a SLAM system hands them over (with their reprojection errors).
    pub observations: Vec<crate::keyframe::Observation>,
}

impl EvalInput {
    /// The pixel classes of the error anatomy ([`classify`]) of this frame with its points.
    pub fn classes(&self) -> Vec<PixelClass> {
        let gt = &self.frame.depth;
        classify(&gt.data, gt.width, gt.height, &self.points)
    }
}

/// Resizes a frame to 256x192 and simulates its sparse points there.
pub fn prepare_frame(frame: &Frame, centres: &[glam::DVec3], config: &SimConfig) -> Result<EvalInput> {
    let small = to_network_resolution(frame)?;
    let sim = simulate_frame(&small, centres, config)?;
    let points = sim.points.iter().map(|p| SparsePoint { u: p.u, v: p.v, depth: p.depth }).collect();
    let observations = sim.observations();
    Ok(EvalInput { frame: small, points, observations })
}

/// Metric sums of every [`Baseline`] on one prepared frame, in [`Baseline::ALL`] order.
pub fn evaluate_frame_baselines(input: &EvalInput) -> Result<Vec<MetricSums>> {
    let gt = &input.frame.depth;
    let classes = input.classes();
    Baseline::ALL
        .iter()
        .map(|b| {
            let pred = b.predict(&input.points, &input.frame.gray.data, gt.width, gt.height)?;
            let mut s = MetricSums::default();
            s.accumulate_classified(&pred, &gt.data, &classes)?;
            Ok(s)
        })
        .collect()
}

/// Evaluates the classical baselines on the first `frames` frames of `dataset` (all when `None`):
/// each frame resized to 256x192, `points` corners simulated with `noise` (seeded), metrics against the
/// resized sensor depth. Runs on all CPU cores; the result does not depend on their number.
pub fn evaluate_baselines(dataset: &Dataset, frames: Option<usize>, points: usize, noise: NoiseMode, seed: u64) -> Result<EvalReport> {
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    if n == 0 {
        // Metrics over no frame are all NaN: a mistake of the caller, not a result.
        return Err(Error::invalid("frames", format!("0 frames of {} selected: at least 1 is needed", dataset.root().display())));
    }
    let config = SimConfig { max_points: points, noise, seed, ..SimConfig::default() };
    let centres = camera_centres(&dataset.poses());
    let workers = std::thread::available_parallelism().map(|p| p.get()).unwrap_or(1).clamp(1, 16).min(n.max(1));

    // Each worker takes frames w, w + workers, ...; results go back in frame order.
    type FrameResult = Result<(Vec<MetricSums>, usize)>;
    let mut results: Vec<Option<FrameResult>> = (0..n).map(|_| None).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let (centres, config) = (&centres, &config);
                scope.spawn(move || {
                    (w..n)
                        .step_by(workers)
                        .map(|i| {
                            let r = dataset.frame(i).and_then(|f| {
                                let input = prepare_frame(&f, centres, config)?;
                                Ok((evaluate_frame_baselines(&input)?, input.points.len()))
                            });
                            (i, r)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            for (i, r) in h.join().expect("evaluation worker panicked") {
                results[i] = Some(r);
            }
        }
    });

    let mut sums = vec![MetricSums::default(); Baseline::ALL.len()];
    let mut total_points = 0usize;
    for r in results {
        let (frame_sums, npts) = r.expect("every frame evaluated")?;
        for (s, f) in sums.iter_mut().zip(&frame_sums) {
            s.add(f);
        }
        total_points += npts;
    }
    let metric_of = |b: Baseline| {
        let i = Baseline::ALL.iter().position(|x| *x == b).expect("baseline listed");
        sums[i].metrics()
    };
    let mut methods = vec![("sparse".to_string(), metric_of(Baseline::Sparse)), ("interp".to_string(), metric_of(INTERP_BASELINE))];
    for b in Baseline::ALL.iter().filter(|b| **b != Baseline::Sparse) {
        methods.push((b.name().to_string(), metric_of(*b)));
    }
    Ok(EvalReport {
        dataset: dataset.kind().name().to_string(),
        sequence: dataset.name(),
        frames: n,
        points_source: "simulated".to_string(),
        noise,
        points,
        mean_points: if n > 0 { total_points as f64 / n as f64 } else { 0.0 },
        seed,
        width: NETWORK_WIDTH,
        height: NETWORK_HEIGHT,
        methods,
        window_steps: Vec::new(),
    })
}
