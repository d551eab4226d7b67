//! Classical baselines on a dataset: `cargo run --release --example eval_baselines -- tum PATH
//! [--frames N] [--points N] [--noise paper|none] [--seed S]`; prints the report JSON.

use std::path::PathBuf;

use codemapping::data::{Dataset, DatasetKind, DatasetOptions, NoiseMode};
use codemapping::eval::evaluate_baselines;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: eval_baselines tum|7scenes PATH [--frames N] [--points N] [--noise paper|none] [--seed S]");
        std::process::exit(2);
    }
    let kind = DatasetKind::parse(&args[0])?;
    let path = PathBuf::from(&args[1]);
    let (mut frames, mut points, mut noise, mut seed) = (None, 1000usize, NoiseMode::Paper, 0u64);
    let mut i = 2;
    while i + 1 < args.len() {
        match args[i].as_str() {
            "--frames" => frames = Some(args[i + 1].parse()?),
            "--points" => points = args[i + 1].parse()?,
            "--noise" => noise = NoiseMode::parse(&args[i + 1])?,
            "--seed" => seed = args[i + 1].parse()?,
            other => return Err(format!("unknown option {other}").into()),
        }
        i += 2;
    }
    let ds = Dataset::open(kind, &path, &DatasetOptions::default())?;
    let t = std::time::Instant::now();
    let report = evaluate_baselines(&ds, frames, points, noise, seed)?;
    eprintln!("{} frames in {:.1} s", report.frames, t.elapsed().as_secs_f64());
    println!("{}", serde_json::to_string_pretty(&report.to_json())?);
    Ok(())
}
