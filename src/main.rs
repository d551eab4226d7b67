//! The `codemapping` command line: parses arguments, calls the library, prints. See README.md.

use std::path::PathBuf;
use std::process::ExitCode;

use codemapping::gpu::GpuContext;
use codemapping::net::{Network, Weights};
use codemapping::{bench, Error, Result};

const USAGE: &str = "\
codemapping: a GPU-first dense mapper for sparse visual SLAM

USAGE:
    codemapping info                          adapter, backend, features and limits
    codemapping bench [--json] [--profile] [--weights FILE] [--runs N]
                                              network timings (medians) on the current adapter

ENVIRONMENT:
    CODEMAPPING_ADAPTER   substring of the adapter name to use (e.g. llvmpipe)
    WGPU_BACKEND          restrict backends (vulkan, metal, dx12, gl)
";

/// Weights used when none are given: the architecture with random (untrained) parameters, from
/// the parity fixtures. Enough for timing; trained weights replace this default in [training].
const DEFAULT_BENCH_WEIGHTS: &[u8] = include_bytes!("../tests/fixtures/net_full.safetensors");

/// Minimal flag parser: `--name value` pairs and boolean `--name` switches.
struct Args {
    rest: Vec<String>,
}

impl Args {
    fn flag(&mut self, name: &str) -> bool {
        if let Some(i) = self.rest.iter().position(|a| a == name) {
            self.rest.remove(i);
            return true;
        }
        false
    }
    fn value(&mut self, name: &str) -> Result<Option<String>> {
        let Some(i) = self.rest.iter().position(|a| a == name) else { return Ok(None) };
        if i + 1 >= self.rest.len() {
            return Err(Error::invalid(name, "needs a value"));
        }
        let v = self.rest.remove(i + 1);
        self.rest.remove(i);
        Ok(Some(v))
    }
    fn number<T: std::str::FromStr>(&mut self, name: &str) -> Result<Option<T>> {
        match self.value(name)? {
            None => Ok(None),
            Some(v) => v.parse().map(Some).map_err(|_| Error::invalid(name, format!("'{v}' is not a valid number"))),
        }
    }
    fn finish(self) -> Result<()> {
        if let Some(a) = self.rest.first() {
            return Err(Error::invalid("command line", format!("unexpected argument '{a}'")));
        }
        Ok(())
    }
}

fn main() -> ExitCode {
    let mut argv: Vec<String> = std::env::args().skip(1).collect();
    if argv.is_empty() || argv[0] == "--help" || argv[0] == "-h" || argv[0] == "help" {
        print!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    let command = argv.remove(0);
    let args = Args { rest: argv };
    let result = match command.as_str() {
        "info" => info(args),
        "bench" => bench_cmd(args),
        other => Err(Error::invalid("command", format!("unknown command '{other}'; run `codemapping --help`"))),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn info(args: Args) -> Result<()> {
    args.finish()?;
    let ctx = GpuContext::new()?;
    let i = &ctx.adapter_info;
    println!("adapter:  {}", i.name);
    println!("backend:  {:?}", i.backend);
    println!("type:     {:?}", i.device_type);
    println!("driver:   {} {}", i.driver, i.driver_info);
    println!("features: {:?}", ctx.features);
    let l = &ctx.limits;
    println!("limits:");
    println!("  max_storage_buffer_binding_size: {}", l.max_storage_buffer_binding_size);
    println!("  max_buffer_size: {}", l.max_buffer_size);
    println!("  max_storage_buffers_per_shader_stage: {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size: {}", l.max_compute_workgroup_storage_size);
    println!("  max_compute_invocations_per_workgroup: {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension: {}", l.max_compute_workgroups_per_dimension);
    Ok(())
}

fn load_weights(path: Option<String>) -> Result<Weights> {
    match path {
        Some(p) => Weights::load(&PathBuf::from(p)),
        None => Weights::from_bytes(DEFAULT_BENCH_WEIGHTS, "embedded bench weights"),
    }
}

fn bench_cmd(mut args: Args) -> Result<()> {
    let json = args.flag("--json");
    let profile = args.flag("--profile");
    let weights_path = args.value("--weights")?;
    let runs: usize = args.number("--runs")?.unwrap_or(20);
    args.finish()?;
    if runs == 0 {
        return Err(Error::invalid("--runs", "must be at least 1"));
    }
    let ctx = GpuContext::new()?;
    let weights = load_weights(weights_path)?;
    let net = Network::new(&ctx, &weights)?;
    let t = bench::time_network(&ctx, &net, 3, runs)?;
    let profile_rows = if profile { bench::profile_network(&ctx, &net)? } else { None };
    if json {
        let mut obj = serde_json::json!({
            "adapter": t.adapter,
            "forward_ms": t.forward_ms,
            "jacobian_ms": t.jacobian_ms,
            "runs": runs,
            "input": format!("{}x{}", net.arch.input_width, net.arch.input_height),
            "gflop_forward": net.arch.flops() as f64 / 1e9,
        });
        if let Some(rows) = &profile_rows {
            obj["profile_ms"] = rows.iter().map(|(k, ms)| serde_json::json!([k, ms])).collect();
        }
        println!("{obj}");
    } else {
        println!("adapter:     {}", t.adapter);
        println!("forward:     {:.2} ms (median of {runs}; {:.2} GFLOP)", t.forward_ms, net.arch.flops() as f64 / 1e9);
        println!("jacobian:    {:.2} ms (median of {runs}; {} code tangents)", t.jacobian_ms, net.code_size());
        match profile_rows {
            Some(rows) => {
                println!("per-kernel GPU time of one forward + Jacobian (timestamp queries):");
                let total: f64 = rows.iter().map(|r| r.1).sum();
                for (k, ms) in &rows {
                    println!("  {ms:8.3} ms  {k}");
                }
                println!("  {total:8.3} ms  total");
            }
            None if profile => println!("(this adapter has no timestamp queries: no per-kernel profile)"),
            None => {}
        }
    }
    Ok(())
}
