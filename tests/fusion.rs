//! TSDF fusion and mesh extraction: the GPU integration kernel against its Rust reference on random
//! depth maps, poses and a random starting state (the volume accumulates, so a random start is
//! what poisoning is for other kernels), the fused intensity included; analytic scenes (plane,
//! sphere) give a mesh within a voxel of the true surface, with the texture's intensity; marching
//! cubes gives closed, consistently oriented meshes on random fields; replacing a keyframe's map
//! equals fusing the new map alone; binary PLY with vertex colours; a decoded map's uncertainty,
//! fusion range and weight against their reference.

mod common;

use codemapping::fusion::{extract_mesh, integrate_ref, ply::ply_bytes, Sign, TsdfConfig, TsdfGrid, TsdfVolume};
use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Pose};
use common::*;
use glam::{DQuat, DVec3};

fn intrinsics() -> Intrinsics {
    Intrinsics::new(60.0, 60.0, 31.5, 23.5, 64, 48).unwrap()
}

fn pose(rx: f64, ry: f64, t: [f64; 3]) -> Pose {
    Pose::from_quat_translation(DQuat::from_rotation_x(rx) * DQuat::from_rotation_y(ry), DVec3::from_array(t)).unwrap()
}

/// Camera-z depth per pixel of the first hit along each ray (`hit(centre, ray) -> ray parameter`
/// with the ray's camera z equal to 1, so that the parameter is the depth); 0 where none.
fn render(k: &Intrinsics, t_wc: &Pose, hit: impl Fn(DVec3, DVec3) -> Option<f64>) -> Vec<f32> {
    let c = t_wc.translation();
    let r = t_wc.rotation_matrix();
    let mut out = vec![0.0f32; (k.width * k.height) as usize];
    for v in 0..k.height {
        for u in 0..k.width {
            let ray = r * k.backproject(u as f64, v as f64, 1.0);
            out[(v * k.width + u) as usize] = hit(c, ray).filter(|t| *t > 0.0).unwrap_or(0.0) as f32;
        }
    }
    out
}

fn plane_z(z0: f64) -> impl Fn(DVec3, DVec3) -> Option<f64> {
    move |c: DVec3, r: DVec3| (r.z.abs() > 1e-9).then(|| (z0 - c.z) / r.z)
}

fn sphere(centre: DVec3, radius: f64) -> impl Fn(DVec3, DVec3) -> Option<f64> {
    move |c: DVec3, r: DVec3| {
        let oc = c - centre;
        let (a, b, cc) = (r.dot(r), 2.0 * oc.dot(r), oc.dot(oc) - radius * radius);
        let disc = b * b - 4.0 * a * cc;
        (disc >= 0.0).then(|| (-b - disc.sqrt()) / (2.0 * a))
    }
}

fn upload(data: &[f32], k: &Intrinsics) -> Tensor {
    Tensor::upload(ctx(), Shape::new(1, 1, k.height, k.width), data).unwrap()
}

/// The test scenes' texture: gray rising linearly with world x from 0.2 (x = -0.6) to 0.8 (x = 0.6).
fn texture(x: DVec3) -> f32 {
    (0.2 + 0.6 * ((x.x + 0.6) / 1.2)).clamp(0.0, 1.0) as f32
}

/// The gray image of `depth` seen from `t_wc`: the texture at each pixel's surface point (0 where
/// the depth is 0).
fn gray_of(k: &Intrinsics, t_wc: &Pose, depth: &[f32]) -> Vec<f32> {
    let (c, r) = (t_wc.translation(), t_wc.rotation_matrix());
    (0..k.width * k.height)
        .map(|i| {
            let d = depth[i as usize] as f64;
            let ray = r * k.backproject((i % k.width) as f64, (i / k.width) as f64, 1.0);
            if d > 0.0 {
                texture(c + d * ray)
            } else {
                0.0
            }
        })
        .collect()
}

fn fuse(volume: &TsdfVolume, maps: &[(&[f32], Pose, Sign)]) {
    let k = intrinsics();
    let mut rec = ctx().recorder("fuse");
    let uploads: Vec<(Tensor, Tensor)> = maps.iter().map(|(d, p, _)| (upload(d, &k), upload(&gray_of(&k, p, d), &k))).collect();
    for ((_, t_wc, sign), (depth, gray)) in maps.iter().zip(&uploads) {
        volume.record_integrate(ctx(), &mut rec, depth, None, gray, &k, t_wc, *sign).unwrap();
    }
    rec.submit();
}

/// Every directed edge of the mesh's triangles appears once at most, and (when `closed`) its
/// reverse exactly once: a consistently oriented (closed) manifold with shared vertices.
fn check_oriented_manifold(mesh: &codemapping::fusion::Mesh, closed: bool) {
    let mut directed = std::collections::HashMap::new();
    for t in &mesh.triangles {
        assert!(t[0] != t[1] && t[1] != t[2] && t[0] != t[2], "degenerate triangle {t:?}");
        for e in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            *directed.entry(e).or_insert(0u32) += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "edge {a}-{b} is used {n} times in one direction");
        if closed {
            assert!(directed.contains_key(&(b, a)), "edge {a}-{b} has no opposite: the mesh is open");
        }
    }
}

#[test]
fn integration_matches_reference() {
    let mut rng = Rng::fresh("integration_matches_reference");
    let k = intrinsics();
    let config = TsdfConfig { origin: [-0.9, -0.7, 0.4], dims: [37, 29, 23], voxel_size: 0.05, truncation: 0.6 };
    let volume = TsdfVolume::new(ctx(), config).unwrap();
    let mut grid = TsdfGrid::empty(config);
    grid.sums = rng.vec(grid.sums.len(), -3.0, 3.0);
    grid.colour = rng.vec(grid.colour.len(), -3.0, 3.0);
    volume.voxels.write(ctx(), &grid.sums).unwrap();
    volume.colour.write(ctx(), &grid.colour).unwrap();
    let (start, start_colour) = (grid.sums.clone(), grid.colour.clone());
    let n = (k.width * k.height) as usize;
    let holes = |rng: &mut Rng, mut d: Vec<f32>| {
        for v in d.iter_mut() {
            if rng.uniform(0.0, 1.0) < 0.1 {
                *v = 0.0;
            }
        }
        d
    };
    let d1 = rng.vec(n, 0.5, 2.0);
    let d1 = holes(&mut rng, d1);
    let d2 = rng.vec(n, 0.5, 2.0);
    let d2 = holes(&mut rng, d2);
    let w1 = rng.vec(n, 0.0, 2.0);
    let (g1, g2) = (rng.vec(n, 0.0, 1.0), rng.vec(n, 0.0, 1.0));
    let p1 = pose(rng.uniform(-0.2, 0.2) as f64, rng.uniform(-0.2, 0.2) as f64, [0.1, -0.05, 0.0]);
    let p2 = pose(rng.uniform(-0.2, 0.2) as f64, rng.uniform(-0.2, 0.2) as f64, [-0.1, 0.05, -0.1]);
    let (t1, t2, tw) = (upload(&d1, &k), upload(&d2, &k), upload(&w1, &k));
    let (tg1, tg2) = (upload(&g1, &k), upload(&g2, &k));
    let mut rec = ctx().recorder("test");
    volume.record_integrate(ctx(), &mut rec, &t1, Some(&tw), &tg1, &k, &p1, Sign::Add).unwrap();
    volume.record_integrate(ctx(), &mut rec, &t2, None, &tg2, &k, &p2, Sign::Remove).unwrap();
    rec.submit();
    integrate_ref(&mut grid, &d1, Some(&w1), &g1, &k, &p1, Sign::Add);
    integrate_ref(&mut grid, &d2, None, &g2, &k, &p2, Sign::Remove);
    let downloaded = volume.download(ctx()).unwrap();
    let (got, got_colour) = (downloaded.sums, downloaded.colour);
    // Tolerance: 1e-5 per sum; a voxel whose projection lies within rounding of a pixel boundary
    // may pick the neighbouring pixel (fused multiply-adds): at most 0.1% of voxels.
    let untouched = got.iter().zip(&start).filter(|(g, s)| g == s).count();
    let off: Vec<usize> = (0..got.len()).filter(|&i| !((got[i] - grid.sums[i]).abs() <= 1e-5)).collect();
    assert!(off.len() * 1000 <= got.len(), "{} of {} sums differ from the reference, first at {:?}", off.len(), got.len(), off.first());
    assert!(3 * untouched < 2 * got.len(), "only {} of {} sums changed: the test saw too little", got.len() - untouched, got.len());
    // The intensity sums, same tolerance; they change exactly where the weights do.
    let off: Vec<usize> = (0..got_colour.len()).filter(|&i| !((got_colour[i] - grid.colour[i]).abs() <= 1e-5)).collect();
    assert!(off.len() * 1000 <= got_colour.len(), "{} of {} intensity sums differ from the reference, first at {:?}", off.len(), got_colour.len(), off.first());
    let changed = got_colour.iter().zip(&start_colour).filter(|(g, s)| g != s).count();
    assert!(3 * changed > got_colour.len(), "only {changed} of {} intensity sums changed", got_colour.len());
}

#[test]
fn a_fused_plane_meshes_within_a_voxel() {
    let k = intrinsics();
    let config = TsdfConfig::covering([-0.6, -0.45, 1.2], [0.6, 0.45, 1.8], 0.02, 4.0).unwrap();
    let volume = TsdfVolume::new(ctx(), config).unwrap();
    let views = [pose(0.0, 0.0, [0.0; 3]), pose(0.1, -0.1, [0.05, 0.0, -0.1]), pose(-0.08, 0.12, [-0.05, 0.03, 0.05])];
    let maps: Vec<Vec<f32>> = views.iter().map(|p| render(&k, p, plane_z(1.5))).collect();
    fuse(&volume, &maps.iter().zip(&views).map(|(d, p)| (d.as_slice(), *p, Sign::Add)).collect::<Vec<_>>());
    let mesh = extract_mesh(&volume.download(ctx()).unwrap(), 0.5);
    assert!(mesh.triangles.len() > 1000, "{} triangles", mesh.triangles.len());
    let worst = mesh.positions.iter().map(|p| (p[2] - 1.5).abs()).fold(0.0f32, f32::max);
    assert!(worst < config.voxel_size, "a vertex is {worst} m off the plane z = 1.5 (voxel {})", config.voxel_size);
    let towards_camera = mesh.normals.iter().filter(|n| n[2] < -0.9).count();
    assert!(towards_camera * 100 >= mesh.normals.len() * 95, "{towards_camera} of {} normals face the cameras", mesh.normals.len());
    // The fused intensity is the texture's at the vertex: within 0.03 (nearest pixel, 2.5 cm of
    // footprint here, and voxels up to a truncation off the surface seeing neighbouring pixels).
    let worst = mesh.positions.iter().zip(&mesh.intensity).map(|(p, i)| (i - texture(DVec3::new(p[0] as f64, 0.0, 0.0))).abs()).fold(0.0f32, f32::max);
    assert!(worst < 0.03, "a vertex's intensity is {worst} off the texture");
    check_oriented_manifold(&mesh, false);
    // Triangles are oriented like the normals.
    for t in mesh.triangles.iter().step_by(97) {
        let [a, b, c] = t.map(|i| glam::Vec3::from_array(mesh.positions[i as usize]));
        let face = (b - a).cross(c - a);
        assert!(face.z < 0.0, "triangle {t:?} faces away from the cameras");
    }
}

#[test]
fn a_fused_sphere_meshes_within_a_voxel() {
    let k = intrinsics();
    let (centre, radius) = (DVec3::new(0.0, 0.0, 2.0), 0.4);
    let config = TsdfConfig::covering([-0.6, -0.6, 1.4], [0.6, 0.6, 2.6], 0.025, 4.0).unwrap();
    let volume = TsdfVolume::new(ctx(), config).unwrap();
    let views = [pose(0.0, 0.0, [0.0; 3]), pose(0.0, 0.15, [-0.3, 0.0, 0.05]), pose(-0.15, 0.0, [0.0, 0.3, 0.05])];
    let maps: Vec<Vec<f32>> = views.iter().map(|p| render(&k, p, sphere(centre, radius))).collect();
    fuse(&volume, &maps.iter().zip(&views).map(|(d, p)| (d.as_slice(), *p, Sign::Add)).collect::<Vec<_>>());
    let mesh = extract_mesh(&volume.download(ctx()).unwrap(), 0.5);
    assert!(mesh.triangles.len() > 500, "{} triangles", mesh.triangles.len());
    let worst = mesh.positions.iter().map(|p| ((DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64) - centre).length() - radius).abs()).fold(0.0f64, f64::max);
    assert!(worst < config.voxel_size as f64, "a vertex is {worst} m off the sphere (voxel {})", config.voxel_size);
    check_oriented_manifold(&mesh, false);
}

/// Marching cubes on random fields (every one of the 256 cases, ambiguous faces included) inside a
/// positive shell: the surface is closed, consistently oriented, with one vertex per crossed edge,
/// and its triangles face the positive side.
#[test]
fn marching_cubes_meshes_are_closed_and_oriented() {
    let mut rng = Rng::fresh("marching_cubes_meshes_are_closed_and_oriented");
    let config = TsdfConfig { origin: [0.0; 3], dims: [9, 8, 7], voxel_size: 0.1, truncation: 0.3 };
    let mut seen = std::collections::HashSet::new();
    for _ in 0..40 {
        let mut grid = TsdfGrid::empty(config);
        for z in 0..7 {
            for y in 0..8 {
                for x in 0..9 {
                    let shell = x == 0 || y == 0 || z == 0 || x == 8 || y == 7 || z == 6;
                    let i = grid.index(x, y, z);
                    grid.sums[2 * i] = if shell { 1.0 } else { rng.uniform(-1.0, 1.0) };
                    grid.sums[2 * i + 1] = 1.0;
                    grid.colour[i] = 0.5;
                }
            }
        }
        // The cases of the cubes clear of the shell.
        for (x, y, z) in (1..7).flat_map(|x| (1..6).flat_map(move |y| (1..5).map(move |z| (x, y, z)))) {
            let corner = |c: u32| grid.sums[2 * grid.index(x + (c & 1), y + ((c >> 1) & 1), z + (c >> 2))] < 0.0;
            seen.insert((0..8).fold(0u32, |m, c| m | (corner(c) as u32) << c));
        }
        let mesh = extract_mesh(&grid, 0.5);
        assert!(!mesh.triangles.is_empty());
        check_oriented_manifold(&mesh, true);
        assert!(mesh.intensity.iter().all(|&i| (i - 0.5).abs() < 1e-6));
        // Facing the positive side: the field a little along the normal is above the field a
        // little against it (trilinear interpolation of the grid).
        let sample = |p: glam::Vec3| -> f32 {
            let g = p / 0.1 - glam::Vec3::splat(0.5);
            let (f, i) = (g - g.floor(), g.floor().as_ivec3());
            let mut v = 0.0;
            for c in 0..8 {
                let o = glam::IVec3::new(c & 1, (c >> 1) & 1, (c >> 2) & 1);
                let q = (i + o).clamp(glam::IVec3::ZERO, glam::IVec3::new(8, 7, 6));
                let w = [0, 1, 2].map(|a| if o[a] == 1 { f[a] } else { 1.0 - f[a] });
                v += w[0] * w[1] * w[2] * grid.sums[2 * grid.index(q.x as u32, q.y as u32, q.z as u32)];
            }
            v
        };
        let (mut agree, mut total) = (0, 0);
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| glam::Vec3::from_array(mesh.positions[i as usize]));
            let n = (b - a).cross(c - a);
            if n.length() < 1e-6 {
                continue;
            }
            let m = (a + b + c) / 3.0;
            let step = n.normalize() * 0.01;
            total += 1;
            agree += (sample(m + step) > sample(m - step)) as usize;
        }
        assert!(agree * 100 >= total * 95, "{agree} of {total} triangles face the positive side");
    }
    assert_eq!(seen.len(), 256, "the random fields missed some of the 256 cases");
}

#[test]
fn replacing_a_keyframe_equals_fusing_the_new_map_alone() {
    let k = intrinsics();
    let config = TsdfConfig::covering([-0.6, -0.45, 1.2], [0.6, 0.45, 1.8], 0.03, 3.0).unwrap();
    let (pa, pb) = (pose(0.05, 0.0, [0.0; 3]), pose(0.0, 0.1, [0.1, 0.0, 0.0]));
    let wrong = render(&k, &pa, plane_z(1.42));
    let right = render(&k, &pa, plane_z(1.5));
    let other = render(&k, &pb, plane_z(1.5));
    let replaced = TsdfVolume::new(ctx(), config).unwrap();
    fuse(&replaced, &[(&wrong, pa, Sign::Add), (&other, pb, Sign::Add)]);
    fuse(&replaced, &[(&wrong, pa, Sign::Remove), (&right, pa, Sign::Add)]);
    let direct = TsdfVolume::new(ctx(), config).unwrap();
    fuse(&direct, &[(&other, pb, Sign::Add), (&right, pa, Sign::Add)]);
    let (got, want) = (replaced.download(ctx()).unwrap(), direct.download(ctx()).unwrap());
    for (what, got, want) in [("sums", &got.sums, &want.sums), ("intensity sums", &got.colour, &want.colour)] {
        let worst = got.iter().zip(want).map(|(g, w)| (g - w).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "replaced volume's {what} differ by {worst} (absolute, sums of order 1)");
        assert!(want.iter().any(|&v| v != 0.0));
    }
}

#[test]
fn ply_is_binary_little_endian_with_normals_and_colours() {
    let k = intrinsics();
    let config = TsdfConfig::covering([-0.6, -0.45, 1.2], [0.6, 0.45, 1.8], 0.05, 3.0).unwrap();
    let volume = TsdfVolume::new(ctx(), config).unwrap();
    let p = Pose::IDENTITY;
    let d = render(&k, &p, plane_z(1.5));
    fuse(&volume, &[(&d, p, Sign::Add)]);
    let mesh = extract_mesh(&volume.download(ctx()).unwrap(), 0.5);
    assert!(!mesh.triangles.is_empty());
    let bytes = ply_bytes(&mesh);
    let end = bytes.windows(11).position(|w| w == b"end_header\n").expect("header end") + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"));
    assert!(header.contains(&format!("element vertex {}\n", mesh.positions.len())));
    assert!(header.contains(&format!("element face {}\n", mesh.triangles.len())));
    assert!(header.contains("property uchar red\nproperty uchar green\nproperty uchar blue\n"));
    assert_eq!(bytes.len() - end, mesh.positions.len() * 27 + mesh.triangles.len() * 13);
    let f = |o: usize| f32::from_le_bytes(bytes[end + o..end + o + 4].try_into().unwrap());
    assert_eq!([f(0), f(4), f(8), f(12), f(16), f(20)], [mesh.positions[0], mesh.normals[0]].concat().as_slice());
    let gray = (mesh.intensity[0] * 255.0).round() as u8;
    assert!(gray > 0, "the texture is at least 0.2");
    assert_eq!(bytes[end + 24..end + 27], [gray; 3]);
    let face = end + mesh.positions.len() * 27;
    assert_eq!(bytes[face], 3);
    let idx = |o: usize| i32::from_le_bytes(bytes[face + 1 + o..face + 5 + o].try_into().unwrap()) as u32;
    assert_eq!([idx(0), idx(4), idx(8)], mesh.triangles[0]);
}

#[test]
fn bad_fusion_inputs_are_errors() {
    let k = intrinsics();
    let config = TsdfConfig::covering([-0.5, -0.5, 1.0], [0.5, 0.5, 2.0], 0.05, 3.0).unwrap();
    let volume = TsdfVolume::new(ctx(), config).unwrap();
    let small = Tensor::upload(ctx(), Shape::new(1, 1, 10, 10), &[1.0; 100]).unwrap();
    let full = upload(&vec![1.0; (k.width * k.height) as usize], &k);
    let mut rec = ctx().recorder("test");
    let err = volume.record_integrate(ctx(), &mut rec, &small, None, &full, &k, &Pose::IDENTITY, Sign::Add).unwrap_err().to_string();
    assert!(err.contains("depth map"), "{err}");
    let err = volume.record_integrate(ctx(), &mut rec, &full, None, &small, &k, &Pose::IDENTITY, Sign::Add).unwrap_err().to_string();
    assert!(err.contains("fusion gray image"), "{err}");
    let err = TsdfConfig::covering([0.0; 3], [1.0, 0.0, 1.0], 0.1, 3.0).unwrap_err().to_string();
    assert!(err.contains("TSDF bounds"), "{err}");
    let err = TsdfConfig::covering([0.0; 3], [1.0; 3], 0.1, 0.5).unwrap_err().to_string();
    assert!(err.contains("truncation"), "{err}");
    let huge = TsdfConfig::covering([0.0; 3], [100.0; 3], 0.01, 3.0).unwrap();
    let err = TsdfVolume::new(ctx(), huge).err().expect("a 10^12-voxel volume was accepted").to_string();
    assert!(err.contains("TSDF dimensions"), "{err}");
}

/// The voxel-block volume: every allocated voxel equals the dense reference of the same grid (the
/// blocks' grid has its origin at 0) with each view counted in the blocks it lists, every voxel the
/// reference puts in the truncation band (tsdf < 1) is allocated, removal undoes, and a plane meshes
/// within a voxel.
#[test]
fn voxel_blocks_match_the_dense_reference() {
    use codemapping::fusion::blocks::{touched_blocks_ref, BlockConfig, BlockVolume, BLOCK};
    let mut rng = Rng::fresh("voxel_blocks_match_the_dense_reference");
    let k = intrinsics();
    let voxel = 0.04f32;
    let config = BlockConfig { voxel_size: voxel, truncation: 0.12, max_blocks: 4096 };
    let mut volume = BlockVolume::new(ctx(), config).unwrap();
    let views = [pose(0.05, -0.1, [0.1, 0.0, 0.0]), pose(-0.1, 0.15, [-0.2, 0.1, 0.1])];
    let maps: Vec<Vec<f32>> = views
        .iter()
        .map(|p| render(&k, p, plane_z(1.5)).iter().map(|d| if rng.uniform(0.0, 1.0) < 0.1 { 0.0 } else { d + rng.uniform(-0.05, 0.05) }).collect())
        .collect();
    let grays: Vec<Vec<f32>> = maps.iter().map(|d| d.iter().map(|_| rng.uniform(0.0, 1.0)).collect()).collect();
    let mut rec = ctx().recorder("test");
    let uploads: Vec<Tensor> = maps.iter().map(|d| upload(d, &k)).collect();
    let gray_uploads: Vec<Tensor> = grays.iter().map(|g| upload(g, &k)).collect();
    for ((t, g), p) in uploads.iter().zip(&gray_uploads).zip(&views) {
        volume.record_integrate(ctx(), &mut rec, t, None, g, &k, p, Sign::Add).unwrap();
    }
    rec.submit();
    volume.check(ctx()).unwrap();
    let grid = volume.download(ctx()).unwrap();
    assert!(volume.allocated() > 20, "{} blocks", volume.allocated());
    assert_eq!(grid.slots.len(), volume.allocated());

    // The dense reference over the allocated blocks' bounding box (origin on the block grid).
    let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
    for b in grid.slots.keys() {
        for a in 0..3 {
            lo[a] = lo[a].min(b[a] - 1);
            hi[a] = hi[a].max(b[a] + 1);
        }
    }
    let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a] + 1) * BLOCK) as u32);
    let origin = [0, 1, 2].map(|a| (lo[a] * BLOCK) as f32 * voxel);
    let dense_config = TsdfConfig { origin, dims, voxel_size: voxel, truncation: config.truncation };
    // `dense`: every view everywhere; `listed`: each view only in the blocks it lists (what the block
    // volume stores: a view updates nothing outside its blocks, e.g. free space far in front).
    let mut dense = TsdfGrid::empty(dense_config);
    let mut listed = TsdfGrid::empty(dense_config);
    for ((d, g), p) in maps.iter().zip(&grays).zip(&views) {
        integrate_ref(&mut dense, d, None, g, &k, p, Sign::Add);
        let mut view = TsdfGrid::empty(dense_config);
        integrate_ref(&mut view, d, None, g, &k, p, Sign::Add);
        let blocks: std::collections::HashSet<[i64; 3]> = touched_blocks_ref(&config, d, &k, p).unwrap().into_iter().collect();
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let b = [x as i64 / BLOCK + lo[0], y as i64 / BLOCK + lo[1], z as i64 / BLOCK + lo[2]];
                    if blocks.contains(&b) {
                        let i = view.index(x, y, z);
                        listed.sums[2 * i] += view.sums[2 * i];
                        listed.sums[2 * i + 1] += view.sums[2 * i + 1];
                        listed.colour[i] += view.colour[i];
                    }
                }
            }
        }
    }
    let (mut compared, mut band, mut off) = (0usize, 0usize, 0usize);
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                let g = [x as i64 + lo[0] * BLOCK, y as i64 + lo[1] * BLOCK, z as i64 + lo[2] * BLOCK];
                let i = dense.index(x, y, z);
                let (sw, w) = (dense.sums[2 * i], dense.sums[2 * i + 1]);
                match grid.sums_at(g).zip(grid.colour_at(g)) {
                    Some(((gsw, gw), gc)) => {
                        compared += 1;
                        let (lsw, lw, lc) = (listed.sums[2 * i], listed.sums[2 * i + 1], listed.colour[i]);
                        if (gsw - lsw).abs() > 1e-5 || (gw - lw).abs() > 1e-5 || (gc - lc).abs() > 1e-5 {
                            off += 1;
                        }
                    }
                    None => {
                        if w > 0.0 && sw < w * 0.999 {
                            band += 1;
                        }
                    }
                }
            }
        }
    }
    // Rounding at pixel boundaries may move a voxel to the neighbouring pixel (as in the dense test).
    assert!(off * 1000 <= compared, "{off} of {compared} allocated voxels differ from the reference");
    assert_eq!(band, 0, "voxels in the truncation band without a block");

    let mesh = extract_mesh(&grid, 0.5);
    assert!(mesh.triangles.len() > 200, "{} triangles", mesh.triangles.len());
    let worst = mesh.positions.iter().map(|p| (p[2] - 1.5).abs()).fold(0.0f32, f32::max);
    assert!(worst < 0.06 + voxel, "a vertex is {worst} m off the plane (noise 5 cm, voxel {voxel})");

    // Removing both maps leaves every allocated voxel at zero weight.
    let mut rec = ctx().recorder("test");
    for ((t, g), p) in uploads.iter().zip(&gray_uploads).zip(&views) {
        volume.record_integrate(ctx(), &mut rec, t, None, g, &k, p, Sign::Remove).unwrap();
    }
    rec.submit();
    volume.check(ctx()).unwrap();
    let after = volume.download(ctx()).unwrap();
    let worst = after.sums.iter().chain(&after.colour).map(|v| v.abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "after removal a sum is {worst}");
}

/// A pool too small refuses the map with an error naming it, and no voxel changes; the refusal is
/// reported once. A map beyond the table's range is refused too.
#[test]
fn a_full_block_pool_refuses_the_map_and_changes_nothing() {
    use codemapping::fusion::blocks::{touched_blocks_ref, BlockConfig, BlockVolume};
    let k = intrinsics();
    let wall = render(&k, &Pose::IDENTITY, plane_z(1.5));
    let gray = upload(&vec![0.5; wall.len()], &k);
    let mut one = vec![0.0f32; wall.len()];
    let centre = (k.height / 2 * k.width + k.width / 2) as usize;
    one[centre] = wall[centre];
    // A pool with room for the one-pixel map's blocks only.
    let base = BlockConfig { voxel_size: 0.04, truncation: 0.12, max_blocks: 1 };
    let needed = touched_blocks_ref(&base, &one, &k, &Pose::IDENTITY).unwrap().len();
    let mut tiny = BlockVolume::new(ctx(), BlockConfig { max_blocks: needed as u32, ..base }).unwrap();
    let fuse = |volume: &mut BlockVolume, depth: &[f32]| {
        let mut rec = ctx().recorder("test");
        volume.record_integrate(ctx(), &mut rec, &upload(depth, &k), None, &gray, &k, &Pose::IDENTITY, Sign::Add).unwrap();
        rec.submit();
        volume.check(ctx())
    };
    fuse(&mut tiny, &one).unwrap();
    let before = tiny.download(ctx()).unwrap();
    assert!(before.sums.iter().skip(1).step_by(2).any(|&w| w > 0.0), "the one-pixel map was not fused");
    let err = fuse(&mut tiny, &wall).unwrap_err().to_string();
    assert!(err.contains("TSDF block pool") && err.contains("full") && err.contains("1 depth map(s)"), "{err}");
    assert!(tiny.download(ctx()).unwrap() == before, "a refused map changed voxels");
    assert_eq!(tiny.allocated(), needed);
    tiny.check(ctx()).unwrap();

    // 512 blocks of 8 voxels of 4 cm: 200 m from the origin is outside the table's range.
    let mut volume = BlockVolume::new(ctx(), BlockConfig { max_blocks: 64, ..base }).unwrap();
    let err = fuse(&mut volume, &vec![200.0f32; wall.len()]).unwrap_err().to_string();
    assert!(err.contains("beyond the 512 blocks"), "{err}");
    assert!(volume.download(ctx()).unwrap().sums.iter().all(|&v| v == 0.0));
}

/// The mark kernel finds exactly the reference's blocks: random depths with holes and jumps, from
/// random poses, voxel size and truncation varied, image sizes even and odd, after poisoning the
/// list it writes. Every block is
/// listed once per map, and the table holds each listed block with a distinct slot.
#[test]
fn the_gpu_block_search_matches_the_reference() {
    use codemapping::fusion::blocks::{block_key, touched_blocks_ref, BlockConfig, BlockVolume};
    use codemapping::gpu::common::record_fill;
    use std::collections::{HashMap, HashSet};
    let mut rng = Rng::fresh("the_gpu_block_search_matches_the_reference");
    // Odd sizes too: the mark kernel's last runs of rows and columns are partial.
    let odd = Intrinsics::new(60.0, 60.0, 34.5, 22.0, 70, 45).unwrap();
    for round in 0..4 {
        let k = if round % 2 == 0 { intrinsics() } else { odd };
        // Every pixel a depth jump: coarse voxels keep the blocks within the pool.
        let voxel = rng.uniform(0.03, 0.06);
        let config = BlockConfig { voxel_size: voxel, truncation: voxel * rng.uniform(2.0, 6.0), max_blocks: 1 << 14 };
        let mut volume = BlockVolume::new(ctx(), config).unwrap();
        let mut expected = HashSet::new();
        for frame in 0..2 {
            let depth: Vec<f32> = (0..k.width * k.height).map(|_| if rng.uniform(0.0, 1.0) < 0.1 { 0.0 } else { rng.uniform(0.3, 5.0) }).collect();
            let t_wc = pose(rng.uniform(-0.5, 0.5) as f64, rng.uniform(-3.0, 3.0) as f64, [rng.uniform(-2.0, 2.0) as f64, 0.5, rng.uniform(-2.0, 2.0) as f64]);
            let reference = touched_blocks_ref(&config, &depth, &k, &t_wc).unwrap();
            assert!(!reference.is_empty());
            let gray = upload(&vec![0.5; depth.len()], &k);
            let mut rec = ctx().recorder("test");
            record_fill(ctx(), &mut rec, &volume.touched, f32::from_bits(0xdead_beef)).unwrap();
            volume.record_integrate(ctx(), &mut rec, &upload(&depth, &k), None, &gray, &k, &t_wc, Sign::Add).unwrap();
            rec.submit();
            volume.check(ctx()).unwrap();
            // This map's list, through the table's keys.
            let keys: Vec<u32> = volume.keys.download(ctx()).unwrap().iter().map(|v| v.to_bits()).collect();
            let touched: Vec<u32> = volume.touched.download(ctx()).unwrap().iter().map(|v| v.to_bits()).collect();
            let by_key: HashMap<u32, [i64; 3]> = reference.iter().map(|b| (block_key(*b), *b)).collect();
            let listed: Vec<u32> = touched.iter().take(reference.len() + 1).map(|&h| keys.get(h as usize).copied().unwrap_or(0)).collect();
            let found: HashSet<u32> = listed.iter().take(reference.len()).copied().collect();
            assert_eq!(found.len(), reference.len(), "round {round} map {frame}: {} distinct listed, {} expected", found.len(), reference.len());
            assert!(found.iter().all(|key| by_key.contains_key(key)), "round {round} map {frame}: a listed block the reference does not touch");
            expected.extend(reference);
        }
        let grid = volume.download(ctx()).unwrap();
        let allocated: HashSet<[i64; 3]> = grid.slots.keys().copied().collect();
        assert_eq!(allocated, expected, "round {round}: the table's blocks");
        assert_eq!(grid.slots.values().collect::<HashSet<_>>().len(), expected.len(), "round {round}: slots are not distinct");
        assert_eq!(volume.allocated(), expected.len());
    }
}

/// A host snapshot restored into a new volume (as after a device fault) holds the same bytes, and
/// both volumes go on identically: dense grid and voxel blocks. A snapshot of the other kind or
/// configuration is refused.
#[test]
fn a_restored_snapshot_continues_like_the_original() {
    use codemapping::fusion::{BlockConfig, Volume, VolumeConfig};
    let mut rng = Rng::fresh("a_restored_snapshot_continues_like_the_original");
    let k = intrinsics();
    let views = [pose(0.05, -0.1, [0.1, 0.0, 0.0]), pose(-0.1, 0.15, [-0.2, 0.1, 0.1]), pose(0.0, 0.05, [0.05, -0.05, 0.0])];
    let maps: Vec<Vec<f32>> = views.iter().map(|p| render(&k, p, plane_z(1.5)).iter().map(|d| d + rng.uniform(-0.03, 0.03)).collect()).collect();
    let dense = VolumeConfig::Dense(TsdfConfig::covering([-1.0, -1.0, 1.0], [1.0, 1.0, 2.0], 0.05, 3.0).unwrap());
    let blocks = VolumeConfig::Blocks(BlockConfig { voxel_size: 0.04, truncation: 0.12, max_blocks: 4096 });
    let fuse_into = |volume: &mut Volume, i: usize| {
        let mut rec = ctx().recorder("test");
        let (t, g) = (upload(&maps[i], &k), upload(&gray_of(&k, &views[i], &maps[i]), &k));
        volume.record_integrate(ctx(), &mut rec, &t, None, &g, &k, &views[i], Sign::Add).unwrap();
        rec.submit();
    };
    for config in [dense, blocks] {
        let mut original = Volume::new(ctx(), config).unwrap();
        fuse_into(&mut original, 0);
        fuse_into(&mut original, 1);
        let snapshot = original.snapshot(ctx()).unwrap();
        assert!(snapshot.bytes() > 0);
        let mut restored = Volume::restore(ctx(), config, &snapshot).unwrap();
        assert!(restored.snapshot(ctx()).unwrap() == snapshot, "{config:?}: the restored volume holds other bytes");
        fuse_into(&mut original, 2);
        fuse_into(&mut restored, 2);
        let (a, b) = (original.snapshot(ctx()).unwrap(), restored.snapshot(ctx()).unwrap());
        assert!(a == b && a != snapshot, "{config:?}: the volumes diverge after the next map");
    }
    let dense_snapshot = Volume::new(ctx(), dense).unwrap().snapshot(ctx()).unwrap();
    let err = Volume::restore(ctx(), blocks, &dense_snapshot).err().expect("a dense snapshot into blocks").to_string();
    assert!(err.contains("TSDF snapshot"), "{err}");
    let smaller = VolumeConfig::Blocks(BlockConfig { voxel_size: 0.05, truncation: 0.12, max_blocks: 4096 });
    let mut volume = Volume::new(ctx(), blocks).unwrap();
    fuse_into(&mut volume, 0);
    let err = Volume::restore(ctx(), smaller, &volume.snapshot(ctx()).unwrap()).err().expect("other voxels").to_string();
    assert!(err.contains("TSDF block snapshot"), "{err}");
}

/// The mapper's depth-to-fusion step against its reference, with invalid, negative, NaN, far and
/// infinite depths among random ones, weighted and not, with a finite and an infinite range.
#[test]
fn the_depth_weights_match_their_reference() {
    use codemapping::fusion::{depth_weights_ref, record_depth_weights, DepthWeights};
    let ctx = ctx();
    let mut rng = Rng::fresh("the_depth_weights_match_their_reference");
    let shape = Shape::new(1, 1, 37, 53);
    let mut depth = rng.vec(shape.numel(), 0.1, 8.0);
    depth[..6].copy_from_slice(&[0.0, -1.0, f32::NAN, f32::INFINITY, 4.0, 4.0f32.next_up()]);
    let log_b = rng.vec(shape.numel(), -6.0, 1.0);
    let (d_t, l_t) = (Tensor::upload(ctx, shape, &depth).unwrap(), Tensor::upload(ctx, shape, &log_b).unwrap());
    let a = rng.uniform(0.5, 3.0);
    for (max, sigma0) in [(4.0, Some(rng.uniform(0.02, 0.5))), (4.0, None), (f32::INFINITY, Some(0.1))] {
        let out = DepthWeights { uncertainty: poisoned(shape), fused_depth: poisoned(shape), weight: poisoned(shape) };
        let mut rec = ctx.recorder("depth weights");
        record_depth_weights(ctx, &mut rec, &d_t, &l_t, a, max, sigma0, &out).unwrap();
        rec.submit();
        let (sigma, fused, weight) = depth_weights_ref(&depth, &log_b, a, max, sigma0);
        let what = format!("max {max}, sigma0 {sigma0:?}");
        // Infinite depth has infinite uncertainty (compared on its own: assert_close takes finite values).
        let got_sigma = out.uncertainty.download(ctx).unwrap();
        assert!(got_sigma[3] == f32::INFINITY && sigma[3] == f32::INFINITY, "{what}: {} {}", got_sigma[3], sigma[3]);
        assert_close(&format!("uncertainty, {what}"), &got_sigma[4..], &sigma[4..], 2e-6);
        assert_eq!(&got_sigma[..3], &sigma[..3], "{what}");
        assert_eq!(out.fused_depth.download(ctx).unwrap(), fused, "fused depth, {what}: a cut, bit for bit");
        assert_close(&format!("weight, {what}"), &out.weight.download(ctx).unwrap(), &weight, 2e-6);
        // Invalid depth has no uncertainty and is not fused; 4 m is inside a 4 m range, the next float is not.
        assert_eq!(&fused[..6], &[0.0, 0.0, 0.0, 0.0, 4.0, if max == 4.0 { 0.0 } else { 4.0f32.next_up() }], "{what}");
        assert_eq!(&sigma[..3], &[0.0; 3], "{what}");
        assert!(sigma0.is_some() || weight.iter().all(|&w| w == 1.0), "{what}");
    }
    let out = DepthWeights::empty(ctx, &d_t);
    let mut rec = ctx.recorder("depth weights, bad input");
    let small = Tensor::empty(ctx, Shape::new(1, 1, 37, 52));
    let errors = [
        record_depth_weights(ctx, &mut rec, &d_t, &small, a, 4.0, None, &out).err().map(|e| e.to_string()),
        record_depth_weights(ctx, &mut rec, &d_t, &l_t, 0.0, 4.0, None, &out).err().map(|e| e.to_string()),
        record_depth_weights(ctx, &mut rec, &d_t, &l_t, a, f32::NAN, None, &out).err().map(|e| e.to_string()),
        record_depth_weights(ctx, &mut rec, &d_t, &l_t, a, 4.0, Some(-1.0), &out).err().map(|e| e.to_string()),
    ];
    let expected = ["[1, 1, 37, 52]", "average depth", "max fusion depth", "uncertainty weight scale"];
    for (err, want) in errors.iter().zip(expected) {
        assert!(err.as_deref().is_some_and(|e| e.contains(want)), "{err:?} should name {want}");
    }
}
