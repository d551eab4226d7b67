//! Shared test helpers: one GPU context per test binary, a seeded RNG, tolerance checks.
#![allow(dead_code)]

use std::sync::OnceLock;

use codemapping::gpu::{common::fill, GpuContext, Shape, Tensor};

pub fn ctx() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| {
        std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
        GpuContext::new().expect("a GPU adapter (on Linux: apt-get install -y mesa-vulkan-drivers)")
    })
}

/// SplitMix64: fresh random inputs, reproducible from the seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    /// A seed that differs per run, printed so that a failure can be replayed.
    pub fn fresh(test: &str) -> Self {
        let seed = std::env::var("CODEMAPPING_TEST_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64);
        eprintln!("{test}: CODEMAPPING_TEST_SEED={seed}");
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// An output tensor poisoned with NaN, so that any element a kernel fails to write shows up.
pub fn poisoned(shape: Shape) -> Tensor {
    let t = Tensor::empty(ctx(), shape);
    fill(ctx(), &t, f32::NAN).unwrap();
    t
}

/// max |got - want| / max |want| (want's max floored at 1e-30); NaN anywhere gives infinity.
pub fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let mut max_err = 0.0f64;
    let mut max_ref = 1e-30f64;
    for (&g, &w) in got.iter().zip(want) {
        if !g.is_finite() || !w.is_finite() {
            return f64::INFINITY;
        }
        max_err = max_err.max((g as f64 - w as f64).abs());
        max_ref = max_ref.max((w as f64).abs());
    }
    max_err / max_ref
}

pub fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f64) {
    let e = rel_err(got, want);
    assert!(e <= tol, "{what}: max|err|/max|ref| = {e:e} > {tol:e}");
}

/// Runs the `codemapping` binary with `args` and extra environment: (success, stdout, stderr).
pub fn run_cli(args: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_codemapping"));
    cmd.args(args).env("XDG_RUNTIME_DIR", "/tmp");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run codemapping");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}
