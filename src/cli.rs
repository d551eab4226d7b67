//! The command line's grammar (clap derive): commands, their options and the value enums, with
//! defaults taken from the library's option types so that they exist once.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use codemapping::data::shards::ShardOptions;
use codemapping::data::{DatasetKind, NoiseMode};
use codemapping::demo as demo_lib;
use codemapping::keyframe::fill::InputFill;
use codemapping::mapper::Refinement;
use codemapping::synth::SynthOptions;

#[derive(Parser)]
#[command(name = "codemapping", version, about = "codemapping: a GPU-first dense mapper for sparse visual SLAM", arg_required_else_help = true)]
#[command(
    after_help = "ENVIRONMENT:\n    CODEMAPPING_ADAPTER   substring of the adapter name to use (e.g. llvmpipe)\n    WGPU_BACKEND          restrict backends (vulkan, metal, dx12, gl)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// The bundled TUM sample end to end through the mapper.
    ///
    /// Simulated sparse SLAM on every K-th frame, prediction, multi-view refinement, TSDF fusion;
    /// writes depth and uncertainty PNGs, previews, mesh.ply, mesh.png and metrics.json.
    Demo(MapperRunArgs),
    /// The same as `demo`, on a dataset.
    Run {
        #[command(flatten)]
        dataset: DatasetArgs,
        #[command(flatten)]
        options: MapperRunArgs,
    },
    /// Depth metrics of the classical baselines and of the network.
    ///
    /// With --multiview also `full` (windows optimised on the GPU); with --slam on the keyframes,
    /// points, poses and windows of a SLAM dump (README.md) instead of simulated ones.
    Eval(EvalArgs),
    /// Training shards for weights_tools/train.py.
    MakeTrainingData(ShardArgs),
    /// The dataset's sensor depth fused into voxel blocks: timing (JSON) and mesh.
    Fuse(FuseArgs),
    /// Procedurally furnished rooms ray-cast on the GPU along hand-held paths.
    ///
    /// 7-Scenes layout (gray, exact 16-bit depth, pose per frame), one folder per scene.
    Synth(SynthArgs),
    /// Adapter, backend, features and limits.
    Info,
    /// Network, window-optimisation and TSDF timings (medians).
    Bench(BenchArgs),
    /// Compiles the mapper's GPU kernels ahead of their first use, in parallel.
    ///
    /// Lavapipe compiles each kernel when it first runs and Mesa caches the result on disk: on a
    /// new machine (or a new driver or codemapping) the first keyframe otherwise waits minutes.
    /// Run it once after installing, e.g. while building a container image.
    Warmup(WarmupArgs),
}

#[derive(clap::Args)]
pub struct WarmupArgs {
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Compiling threads, one GPU context each (default: the host's cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// TSDF voxel size in metres that the mapper will use (its kernels depend on it).
    #[arg(long, value_name = "M", default_value_t = 0.02)]
    pub voxel: f32,
}

/// `--dataset tum|7scenes --path DIR` of the dataset commands.
#[derive(clap::Args)]
pub struct DatasetArgs {
    /// Layout of the dataset folder.
    #[arg(long, value_enum, ignore_case = true)]
    pub dataset: DatasetChoice,
    /// The dataset folder.
    #[arg(long, value_name = "DIR")]
    pub path: PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum DatasetChoice {
    /// TUM RGB-D
    Tum,
    /// Microsoft 7-Scenes layout (also ScanNet-style exports)
    #[value(name = "7scenes", alias = "7-scenes", alias = "scannet")]
    SevenScenes,
}

impl DatasetArgs {
    pub fn kind(&self) -> DatasetKind {
        match self.dataset {
            DatasetChoice::Tum => DatasetKind::Tum,
            DatasetChoice::SevenScenes => DatasetKind::SevenScenes,
        }
    }
}

/// The fill of the network's interpolation input channel.
#[derive(Clone, Copy, ValueEnum)]
pub enum FillChoice {
    /// Piecewise-linear in inverse depth over the points' Delaunay triangles
    Linear,
    /// Linear, but across a depth jump each pixel takes the side it reaches without crossing an image edge
    EdgeAware,
}

impl From<FillChoice> for InputFill {
    fn from(f: FillChoice) -> InputFill {
        match f {
            FillChoice::Linear => InputFill::Linear,
            FillChoice::EdgeAware => InputFill::EdgeAware,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum NoiseChoice {
    /// The paper's reprojection-noise rule
    Paper,
    /// Sensor depth at the corners
    None,
}

impl From<NoiseChoice> for NoiseMode {
    fn from(n: NoiseChoice) -> NoiseMode {
        match n {
            NoiseChoice::Paper => NoiseMode::Paper,
            NoiseChoice::None => NoiseMode::None,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum RefineChoice {
    /// Refine only weights whose code has a per-pixel basis (not the embedded v2)
    Auto,
    On,
    Off,
}

impl From<RefineChoice> for Refinement {
    fn from(r: RefineChoice) -> Refinement {
        match r {
            RefineChoice::Auto => Refinement::Auto,
            RefineChoice::On => Refinement::Always,
            RefineChoice::Off => Refinement::Never,
        }
    }
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum Factor {
    Photometric,
    Reprojection,
    Geometric,
    /// Each keyframe's depth at its SLAM keypoints, held to the single-view prediction.
    Points,
}

/// The options of `demo` and `run`.
#[derive(clap::Args)]
pub struct MapperRunArgs {
    /// Output folder [default: codemapping-demo, or codemapping-run for `run`]
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Frames of the sequence used (all when absent).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Every K-th frame is a keyframe.
    #[arg(long, value_name = "K", default_value_t = demo_lib::DemoOptions::default().stride)]
    pub stride: usize,
    /// TSDF voxel size in metres.
    #[arg(long, value_name = "M", allow_negative_numbers = true, default_value_t = demo_lib::DemoOptions::default().voxel_size)]
    pub voxel: f32,
    /// Align an unknown SLAM scale (monocular SLAM).
    #[arg(long)]
    pub monocular: bool,
    /// The SLAM scale the monocular mode emulates.
    #[arg(long, value_name = "S", allow_negative_numbers = true, default_value_t = demo_lib::DemoOptions::default().slam_scale)]
    pub slam_scale: f64,
    /// Real SLAM keyframes (a dump, README.md) instead of simulated ones.
    #[arg(long, value_name = "DIR")]
    pub slam: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Weights file (the embedded weights when absent).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Multi-view refinement: auto skips it for weights whose code has no per-pixel basis.
    #[arg(long, value_enum, default_value_t = RefineChoice::Auto)]
    pub refine: RefineChoice,
    /// Predict from the image alone, not also from its mirror image: half the network's time, and
    /// 0.2-0.6% more depth error on TUM fr1/rpy (weights_tools/MODEL_CARD.md, session 23).
    #[arg(long)]
    pub no_flip_average: bool,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Frames evaluated (with --slam: keyframes).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Simulated sparse points per frame.
    #[arg(long, value_name = "N", default_value_t = 1000)]
    pub points: usize,
    #[arg(long, value_enum, ignore_case = true, default_value_t = NoiseChoice::Paper)]
    pub noise: NoiseChoice,
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Weights file (the embedded weights when absent).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// The network's interpolation input channel [default: the weights' `input_fill`].
    #[arg(long, value_enum, value_name = "FILL")]
    pub input_fill: Option<FillChoice>,
    /// Predict from the image alone, not also from its mirror image: half the network's time, and
    /// 0.2-0.6% more depth error on TUM fr1/rpy (weights_tools/MODEL_CARD.md, session 23).
    #[arg(long)]
    pub no_flip_average: bool,
    /// One JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also `full`: every K-th frame a keyframe, windows optimised on the GPU.
    #[arg(long)]
    pub multiview: bool,
    /// Keyframe stride of --multiview.
    #[arg(long, value_name = "K")]
    pub stride: Option<usize>,
    /// Gauss-Newton iterations per level, fine to coarse (default 0,8,4).
    #[arg(long, value_name = "I0,I1,I2", value_delimiter = ',')]
    pub iterations: Option<Vec<u32>>,
    /// Level-0 photometric residuals every N pixels (1 to 16).
    #[arg(long, value_name = "N")]
    pub photometric_step: Option<u32>,
    /// Weight of the zero-code prior [default: 1].
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub prior: Option<f32>,
    /// Huber threshold of the photometric residual (intensity in [0, 1]).
    #[arg(long, value_name = "DELTA", allow_negative_numbers = true)]
    pub photometric_huber: Option<f32>,
    /// Weigh each photometric residual by its variance under the network's depth uncertainty and
    /// the poses' misregistration, against image noise SIGMA (intensity in [0, 1]) [default: 0.08].
    #[arg(long, value_name = "SIGMA", allow_negative_numbers = true, conflicts_with = "no_photometric_uncertainty")]
    pub photometric_uncertainty: Option<f32>,
    /// The misregistration of the fixed poses (level-0 pixels) in the uncertainty term [default: 1].
    #[arg(long, value_name = "PIXELS", allow_negative_numbers = true)]
    pub photometric_misregistration: Option<f32>,
    /// Photometric weights without the uncertainty term (Huber and factor weight only).
    #[arg(long)]
    pub no_photometric_uncertainty: bool,
    /// Weigh each geometric residual by its variance under both keyframes' depth uncertainty,
    /// against proximity noise SIGMA [default: off].
    #[arg(long, value_name = "SIGMA", allow_negative_numbers = true)]
    pub geometric_uncertainty: Option<f32>,
    /// The photometric factor without its affine brightness per pair (fitted by default).
    #[arg(long)]
    pub no_photometric_brightness: bool,
    /// Weight of the point factor (each keyframe's depth at its SLAM keypoints held to the
    /// single-view prediction) [default: 100].
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub point_weight: Option<f32>,
    /// Huber threshold of the point factor (proximity units) [default: 0.01].
    #[arg(long, value_name = "DELTA", allow_negative_numbers = true)]
    pub point_huber: Option<f32>,
    /// The factors used (the per-factor ablation) [default: photometric,geometric,points]
    #[arg(long, value_enum, value_delimiter = ',')]
    pub factors: Option<Vec<Factor>>,
    /// The keyframes, points, poses and windows of a SLAM dump (README.md) instead of simulated ones.
    #[arg(long, value_name = "DIR")]
    pub slam: Option<PathBuf>,
    /// Side-by-side PNGs of 4 frames (gray + points, prediction, uncertainty, ground truth, error).
    #[arg(long, value_name = "DIR")]
    pub previews: Option<PathBuf>,
    /// Uncertainty gates: a method `gated_G` per value, the network where its uncertainty is at
    /// most G x its depth and the interpolation elsewhere (simulated points only).
    #[arg(long, value_name = "G,G,...", value_delimiter = ',', allow_negative_numbers = true)]
    pub gate: Vec<f32>,
}

#[derive(clap::Args)]
pub struct ShardArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[arg(long, value_name = "N", default_value_t = ShardOptions::default().samples_per_frame)]
    pub samples_per_frame: usize,
    #[arg(long, value_name = "N", default_value_t = ShardOptions::default().points_min)]
    pub points_min: usize,
    #[arg(long, value_name = "N", default_value_t = ShardOptions::default().points_max)]
    pub points_max: usize,
    #[arg(long, value_enum, ignore_case = true, default_value_t = NoiseChoice::Paper)]
    pub noise: NoiseChoice,
    #[arg(long, value_name = "S", default_value_t = ShardOptions::default().seed)]
    pub seed: u64,
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    #[arg(long, value_name = "K", default_value_t = ShardOptions::default().stride)]
    pub stride: usize,
    #[arg(long, value_name = "N", default_value_t = ShardOptions::default().samples_per_shard)]
    pub samples_per_shard: usize,
    #[arg(long, value_name = "A", allow_negative_numbers = true, default_value_t = ShardOptions::default().avg_depth)]
    pub avg_depth: f32,
    #[arg(long, value_name = "A", allow_negative_numbers = true, default_value_t = ShardOptions::default().reproj_avg_px)]
    pub reproj_avg_px: f32,
    #[arg(long, value_name = "P", allow_negative_numbers = true, default_value_t = ShardOptions::default().crop_probability)]
    pub crop_probability: f64,
    /// That share of the points gets a 4-20 px reprojection error and the depth error it implies
    /// (gross outliers, as real SLAM has).
    #[arg(long, value_name = "F", allow_negative_numbers = true, default_value_t = ShardOptions::default().outlier_fraction)]
    pub outliers: f64,
    /// The interpolation input channel's fill (the network trained on these shards must say the same
    /// in its weights' `input_fill`).
    #[arg(long, value_enum, value_name = "FILL", default_value_t = FillChoice::Linear)]
    pub input_fill: FillChoice,
    /// Store depth as f32 (default f16).
    #[arg(long)]
    pub f32: bool,
    #[arg(long)]
    pub overwrite: bool,
}

#[derive(clap::Args)]
pub struct FuseArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// The mesh (.ply).
    #[arg(long, value_name = "MESH.ply")]
    pub out: PathBuf,
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    #[arg(long, value_name = "M", allow_negative_numbers = true, default_value_t = 0.02)]
    pub voxel: f32,
    /// Truncation distance [default: 4 voxels]
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub truncation: Option<f32>,
    #[arg(long, value_name = "M", allow_negative_numbers = true, default_value_t = 4.0)]
    pub max_depth: f32,
    /// Also write the exact depth input and frames.json, for another fusion implementation.
    #[arg(long, value_name = "DIR")]
    pub dump: Option<PathBuf>,
    /// Also fuse the frames again into a second volume with timestamp queries, and report each
    /// kernel's median GPU time per frame (the timed integrations stay unprofiled).
    #[arg(long)]
    pub profile: bool,
}

#[derive(clap::Args)]
pub struct SynthArgs {
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[arg(long, value_name = "N", default_value_t = SynthOptions::default().scenes)]
    pub scenes: u32,
    #[arg(long, value_name = "N", default_value_t = SynthOptions::default().frames_per_scene)]
    pub frames_per_scene: u32,
    #[arg(long, value_name = "S", default_value_t = SynthOptions::default().seed)]
    pub seed: u64,
    #[arg(long, value_name = "W", default_value_t = SynthOptions::default().width)]
    pub width: u32,
    #[arg(long, value_name = "H", default_value_t = SynthOptions::default().height)]
    pub height: u32,
    /// Crop surface textures from these real frames (never the evaluation sequence); repeatable.
    #[arg(long, value_name = "DIR")]
    pub textures: Vec<PathBuf>,
    /// Kinect-like holes, noise and quantisation.
    #[arg(long)]
    pub kinect: bool,
    /// RealSense-like (active stereo) depth: the right imager's shadow, correlated noise, speckle holes.
    #[arg(long, conflicts_with = "kinect")]
    pub realsense: bool,
    /// One camera response and exposure per scene (frames agree photometrically; for multi-view
    /// evaluation).
    #[arg(long)]
    pub steady_camera: bool,
    #[arg(long, value_name = "FILE.png")]
    pub contact_sheet: Option<PathBuf>,
    #[arg(long)]
    pub overwrite: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// One JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Per-kernel GPU times (timestamp queries).
    #[arg(long)]
    pub profile: bool,
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    #[arg(long, value_name = "N", default_value_t = 20)]
    pub runs: usize,
    /// Level-0 photometric residuals every N pixels (1 to 16).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub photometric_step: u32,
    /// The window's Gauss-Newton iterations per level, fine to coarse (default 0,8,4).
    #[arg(long, value_name = "I0,I1,I2", value_delimiter = ',')]
    pub iterations: Option<Vec<u32>>,
}
