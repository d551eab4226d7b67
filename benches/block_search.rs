//! Host block search of the voxel-block TSDF (`touched_blocks`, with its recent-key filter) against
//! its plain reference (`touched_blocks_ref`), in the same process, on the bundled sample's sensor
//! depth at 256x192 (2 cm voxels, 8 cm truncation, 4 m cap, as `codemapping fuse`).
//! `cargo bench --bench block_search` prints the median per frame of 5 passes over the 40 frames.

use std::time::Instant;

use codemapping::bench::median;
use codemapping::data::resize::to_network_resolution;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::demo::bundled_sample;
use codemapping::fusion::blocks::{touched_blocks, touched_blocks_ref, BlockConfig};

fn main() {
    let ds = Dataset::open(DatasetKind::Tum, &bundled_sample(), &DatasetOptions::default()).expect("bundled sample");
    let frames: Vec<_> = (0..ds.len())
        .map(|i| {
            let f = to_network_resolution(&ds.frame(i).unwrap()).unwrap();
            let depth: Vec<f32> = f.depth.data.iter().map(|&d| if d > 0.0 && d <= 4.0 { d } else { 0.0 }).collect();
            (depth, f.intrinsics, f.pose)
        })
        .collect();
    let config = BlockConfig { voxel_size: 0.02, truncation: 0.08, max_blocks: 32768 };
    let mut fast_ms: Vec<f64> = Vec::new();
    let mut ref_ms: Vec<f64> = Vec::new();
    let mut blocks = 0;
    for _ in 0..5 {
        for (depth, k, pose) in &frames {
            let t = Instant::now();
            let a = touched_blocks(&config, depth, k, pose);
            fast_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let b = touched_blocks_ref(&config, depth, k, pose);
            ref_ms.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(a, b, "the filter changed the result");
            blocks += a.len();
        }
    }
    let (f, r) = (median(&fast_ms), median(&ref_ms));
    println!("block search, {} frames x 5: touched_blocks {f:.2} ms, touched_blocks_ref {r:.2} ms (ratio {:.3}), {:.0} blocks per frame", frames.len(), f / r, blocks as f64 / (5 * frames.len()) as f64);
}
