//! `H = sum w J^T J`, `g = sum w J^T e` by a deterministic tiled reduction
//! (`wgsl/optim/normal_equations.wgsl`), and the damped Cholesky solve
//! `(H + lambda diag(H) + mu I) delta = -g` (`wgsl/optim/cholesky.wgsl`), with Rust references.

use std::fmt::Write;

use crate::gpu::common::flat_workgroups_of;
use crate::gpu::{with_constants, Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

const REDUCE_SRC: &str = include_str!("../../wgsl/optim/normal_equations.wgsl");
const CHOLESKY_SRC: &str = include_str!("../../wgsl/optim/cholesky.wgsl");

/// Largest number of unknowns the solver takes (the window is at most 4 x 32 = 128).
pub const MAX_UNKNOWNS: u32 = 256;

/// Shape of the reduction buffer for `m` residuals, `k` unknowns, `rows_per_partial` rows per tile:
/// per tile `H` (k x k), `g` (k), cost (1), and one row more (room for the packed partials of the
/// whole-triangle reduction after the result's row).
pub fn system_shape(m: u32, k: u32, rows_per_partial: u32) -> Shape {
    Shape::new(1, 1, m.div_ceil(rows_per_partial.max(1)) + 1, k * k + k + 1)
}

/// The gram flavour's grid: samples of a level of width `level_w` and `plane` pixels on the
/// grid of spacing `step`, `sw` samples per row (`photometric::record_photometric_merged`).
#[derive(Clone, Copy)]
struct GramGrid {
    level_w: u32,
    plane: u32,
    step: u32,
    sw: u32,
}

/// How the reduction loads its Jacobian rows.
#[derive(Clone, Copy, PartialEq)]
enum Loads {
    /// One value at a time.
    Scalar,
    /// Row-major rows, K a multiple of 4: a block's 8 columns of a row as two vec4s.
    RowVec4,
    /// Planar (gram) rows that are consecutive pixels (step 1; planes, tiles and M multiples of
    /// 4): one column of 4 consecutive rows as a vec4.
    ColumnVec4,
}

/// The loads for a reduction of `m` rows of `k` unknowns in tiles of `rows` rows. llvmpipe loads
/// storage lane by lane, so a vec4 load costs about what one scalar load does.
fn loads(m: u32, k: u32, rows: u32, gram: Option<GramGrid>) -> Loads {
    match gram {
        None if k % 4 == 0 => Loads::RowVec4,
        Some(g) if g.step == 1 && g.plane % 4 == 0 && m % 4 == 0 && rows % 4 == 0 => Loads::ColumnVec4,
        _ => Loads::Scalar,
    }
}

/// Largest K whose whole upper triangle one invocation accumulates (`whole_triangle`: 528
/// accumulators at 32).
const WHOLE_TRIANGLE_MAX_K: u32 = 32;

/// Whether the reduction runs `whole_triangle` and `packed_tree` instead of `partial_sums` and
/// `tree`: the gram flavour with column loads (each Jacobian value then loaded once per partial)
/// and at most [`WHOLE_TRIANGLE_MAX_K`] unknowns.
fn whole_triangle(m: u32, k: u32, rows: u32, gram: Option<GramGrid>) -> bool {
    gram.is_some() && loads(m, k, rows, gram) == Loads::ColumnVec4 && k <= WHOLE_TRIANGLE_MAX_K
}

/// `whole_triangle`'s body: every entry on or above the diagonal, g and the cost as named
/// accumulators, with `partial_sums`' products in its order (`row_body` there), stored packed.
fn whole_triangle_body(k: u32) -> String {
    let mut body = String::new();
    writeln!(body, "    var cost = 0.0;").unwrap();
    for a in 0..k {
        writeln!(body, "    var g{a} = 0.0;").unwrap();
        for b in a..k {
            writeln!(body, "    var a{a}_{b} = 0.0;").unwrap();
        }
    }
    writeln!(body, "    for (var r4 = first; r4 < last; r4 += 4u) {{").unwrap();
    for a in 0..k {
        writeln!(body, "        let c{a} = col4(r4, {a}u);").unwrap();
    }
    for (q, comp) in ["x", "y", "z", "w"].iter().enumerate() {
        writeln!(body, "        {{\n        let r = r4 + {q}u;\n        let w = wts[r];\n        let e = res[r];\n        let we = w * e;").unwrap();
        writeln!(body, "        cost = fma(we, e, cost);\n        cost = cost + extra[r];").unwrap();
        for a in 0..k {
            writeln!(body, "        let y{a} = c{a}.{comp};\n        let x{a} = w * y{a};\n        g{a} = fma(y{a}, we, g{a});").unwrap();
        }
        for a in 0..k {
            for b in a..k {
                writeln!(body, "        a{a}_{b} = fma(x{a}, y{b}, a{a}_{b});").unwrap();
            }
        }
        writeln!(body, "        }}").unwrap();
    }
    writeln!(body, "    }}").unwrap();
    writeln!(body, "    var packed: array<f32, PACKED>;").unwrap();
    let mut e = 0;
    for a in 0..k {
        for b in a..k {
            writeln!(body, "    packed[{e}] = a{a}_{b};").unwrap();
            e += 1;
        }
    }
    for a in 0..k {
        writeln!(body, "    packed[{}] = g{a};", e + a).unwrap();
    }
    writeln!(body, "    packed[{}] = cost;", e + k).unwrap();
    writeln!(body, "    for (var i = 0u; i < PACKED; i++) {{\n        partials[ENTRIES + i * PARTIALS + t] = packed[i];\n    }}").unwrap();
    body
}

/// The reduction kernel's source: the template with its 8 x 8 blocks of accumulators unrolled (and
/// `whole_triangle`'s body where [`whole_triangle`] holds).
fn reduction_source(m: u32, k: u32, rows: u32, partials: u32, gram: Option<GramGrid>) -> String {
    let loads = loads(m, k, rows, gram);
    let whole_body = if whole_triangle(m, k, rows, gram) { whole_triangle_body(k) } else { String::new() };
    let (mut diag_acc, mut diag_store, mut off_acc, mut off_store) = (String::new(), String::new(), String::new(), String::new());
    // The body of one row `r`. With `preloaded = Some(q)` the block's columns of 4 rows are
    // already in c0..c7 (i0's) and d0..d7 (j0's) and row r is their component q; with RowVec4 the
    // body loads the row's columns itself as the vec4s c0, c1 (and d0, d1).
    let row_body = |diag: bool, preloaded: Option<usize>| -> String {
        let mut body = String::new();
        let value = |v: &str, a: usize, base: &str| match preloaded {
            Some(q) => format!("{v}{a}.{}", ["x", "y", "z", "w"][q]),
            None if loads == Loads::RowVec4 => format!("{v}{}.{}", a / 4, ["x", "y", "z", "w"][a % 4]),
            None => format!("col(r, {base} + {a}u)"),
        };
        if loads == Loads::RowVec4 {
            for (v, base) in [("c", "i0"), ("d", "j0")].into_iter().take(if diag { 1 } else { 2 }) {
                writeln!(body, "            let {v}0 = col4(r, {base});").unwrap();
                writeln!(body, "            let {v}1 = col4(r, {base} + 4u);").unwrap();
            }
        }
        writeln!(body, "            let w = wts[r];").unwrap();
        if diag {
            writeln!(body, "            let e = res[r];").unwrap();
            writeln!(body, "            let we = w * e;").unwrap();
            writeln!(body, "            cost = fma(we, e, cost);").unwrap();
            if gram.is_some() {
                writeln!(body, "            if (bi == 0u) {{ cost = cost + extra[r]; }}").unwrap();
            }
        }
        for a in 0..8 {
            if diag {
                writeln!(body, "            let y{a} = {};", value("c", a, "i0")).unwrap();
            } else {
                writeln!(body, "            let x{a} = w * {};", value("c", a, "i0")).unwrap();
                writeln!(body, "            let y{a} = {};", value("d", a, "j0")).unwrap();
            }
        }
        for a in 0..8 {
            if diag {
                writeln!(body, "            let x{a} = w * y{a};").unwrap();
                writeln!(body, "            g{a} = fma(y{a}, we, g{a});").unwrap();
            }
            for b in if diag { a..8 } else { 0..8 } {
                writeln!(body, "            a{a}_{b} = fma(x{a}, y{b}, a{a}_{b});").unwrap();
            }
        }
        body
    };
    // The loop over a tile's rows: 4 at a time when a column of 4 rows loads as one vec4.
    let rows_loop = |diag: bool| -> String {
        if loads != Loads::ColumnVec4 {
            return format!("        for (var r = first; r < last; r++) {{\n{}        }}\n", row_body(diag, None));
        }
        let mut body = String::new();
        for (v, base) in [("c", "i0"), ("d", "j0")].into_iter().take(if diag { 1 } else { 2 }) {
            for a in 0..8 {
                writeln!(body, "            let {v}{a} = col4(r4, {base} + {a}u);").unwrap();
            }
        }
        for q in 0..4 {
            writeln!(body, "            {{\n            let r = r4 + {q}u;").unwrap();
            body.push_str(&row_body(diag, Some(q)));
            writeln!(body, "            }}").unwrap();
        }
        format!("        for (var r4 = first; r4 < last; r4 += 4u) {{\n{body}        }}\n")
    };
    writeln!(diag_acc, "        var cost = 0.0;").unwrap();
    for a in 0..8 {
        writeln!(diag_acc, "        var g{a} = 0.0;").unwrap();
        writeln!(diag_store, "        if (i0 + {a}u < K) {{ store(t, i0 + {a}u, K, g{a}); }}").unwrap();
        for b in a..8 {
            writeln!(diag_acc, "        var a{a}_{b} = 0.0;").unwrap();
            writeln!(diag_store, "        if (i0 + {b}u < K) {{ store(t, i0 + {a}u, i0 + {b}u, a{a}_{b}); }}").unwrap();
        }
        for b in 0..8 {
            writeln!(off_acc, "        var a{a}_{b} = 0.0;").unwrap();
            writeln!(off_store, "        if (j0 + {b}u < K) {{ store(t, i0 + {a}u, j0 + {b}u, a{a}_{b}); }}").unwrap();
        }
    }
    writeln!(diag_store, "        if (bi == 0u) {{ store(t, K, K, cost); }}").unwrap();
    let mut decl = String::new();
    let col4 = |what: &str, index: &str| {
        format!("// {what} (0 past K).\nfn col4(r: u32, c: u32) -> vec4<f32> {{\n    if (c < K) {{\n        return jac[{index}];\n    }}\n    return vec4<f32>(0.0);\n}}\n")
    };
    let (jac_type, column_fn) = match loads {
        Loads::Scalar => {
            let index = if gram.is_some() { "c * PLANE + sample_pixel(r)" } else { "r * K + c" };
            ("f32", format!("// Value c of Jacobian row r (0 past K).\nfn col(r: u32, c: u32) -> f32 {{\n    if (c < K) {{\n        return jac[{index}];\n    }}\n    return 0.0;\n}}\n"))
        }
        Loads::RowVec4 => ("vec4<f32>", col4("Values c..c+3 of Jacobian row r (c a multiple of 4)", "(r * K + c) / 4u")),
        Loads::ColumnVec4 => ("vec4<f32>", col4("Value c of Jacobian rows r..r+3 (r a multiple of 4)", "(c * PLANE + r) / 4u")),
    };
    if let Some(g) = gram {
        decl = format!(
            "@group(0) @binding(4) var<storage, read> extra: array<f32>;\nconst LEVEL_W: u32 = {}u;\nconst PLANE: u32 = {}u;\nconst STEP: u32 = {}u;\nconst SW: u32 = {}u;\n{}\nfn sample_pixel(r: u32) -> u32 {{\n    let p = grid_pixel(vec2<u32>(r % SW, r / SW));\n    return p.y * LEVEL_W + p.x;\n}}\n",
            g.level_w,
            g.plane,
            g.step,
            g.sw,
            super::warp::SAMPLE_GRID_SRC
        );
    }
    with_constants(
        &REDUCE_SRC
            .replace("///JAC_TYPE", jac_type)
            .replace("///GRAM_DECL", &decl)
            .replace("///COLUMN_FN", &column_fn)
            .replace("///DIAG_ACCUMULATORS", &diag_acc)
            .replace("///DIAG_LOOP", &rows_loop(true))
            .replace("///DIAG_STORE", &diag_store)
            .replace("///OFF_ACCUMULATORS", &off_acc)
            .replace("///OFF_LOOP", &rows_loop(false))
            .replace("///OFF_STORE", &off_store)
            .replace("///WHOLE_BODY", &whole_body),
        &[
            ("M", m),
            ("K", k),
            ("HB", k.div_ceil(8)),
            ("HBLOCKS", h_blocks(k)),
            ("ROWS", rows),
            ("PARTIALS", partials),
            ("GROUPS_X", partial_sum_groups(k, partials)[0]),
            ("WHOLE_GROUPS_X", flat_workgroups_of(partials, 8)[0]),
        ],
    )
}

/// 8 x 8 blocks on or above the diagonal of the `k`-square `H`.
fn h_blocks(k: u32) -> u32 {
    let nb = k.div_ceil(8);
    nb * (nb + 1) / 2
}

/// Workgroups of `partial_sums`: one invocation per (block, partial), 64 per workgroup.
fn partial_sum_groups(k: u32, partials: u32) -> [u32; 3] {
    flat_workgroups_of(h_blocks(k) * partials, 64)
}

/// Records the reduction of `m` residuals (`jac` `[m, k]` row-major, `res` and `wts` `[m]`) into
/// `out` ([`system_shape`]), whose first `k * k + k + 1` values end up as `H` (row-major), `g` and
/// the cost `sum w e^2`. Sums run over tiles of `rows_per_partial` rows in row order, then pairwise
/// over tiles (one dispatch each): the same bytes on every run.
#[allow(clippy::too_many_arguments)]
pub fn record_normal_equations(
    ctx: &GpuContext,
    rec: &mut Recorder,
    jac: &Tensor,
    res: &Tensor,
    wts: &Tensor,
    k: u32,
    rows_per_partial: u32,
    out: &Tensor,
) -> Result<()> {
    if k == 0 || k > MAX_UNKNOWNS {
        return Err(Error::invalid("normal equations", format!("{k} unknowns (1..={MAX_UNKNOWNS})")));
    }
    let m = res.shape.numel() as u32;
    if m == 0 {
        return Err(Error::invalid("normal equations", "no residuals"));
    }
    if jac.shape.numel() != (m * k) as usize || wts.shape.numel() != m as usize {
        return Err(Error::invalid("normal equations", format!("jacobian {} / weights {} do not match {m} residuals x {k} unknowns", jac.shape, wts.shape)));
    }
    let key = format!("normal_equations_m{m}_k{k}_r{rows_per_partial}");
    record_reduction(ctx, rec, &key, m, k, rows_per_partial, None, &[jac, res, wts, out])
}

/// Checks the tiling and the output (`buffers`' 4th) of a reduction of `m` rows of `k` unknowns,
/// then records its partial sums and their pairwise sum (`tree` only when there is more than one
/// partial; `packed_tree` always, since it also unpacks): both flavours of the normal equations.
#[allow(clippy::too_many_arguments)]
fn record_reduction(
    ctx: &GpuContext,
    rec: &mut Recorder,
    key: &str,
    m: u32,
    k: u32,
    rows_per_partial: u32,
    gram: Option<GramGrid>,
    buffers: &[&Tensor],
) -> Result<()> {
    if rows_per_partial == 0 {
        return Err(Error::invalid("normal equations", "rows per partial sum must be > 0"));
    }
    let out = buffers[3];
    if out.shape != system_shape(m, k, rows_per_partial) || !out.is_contiguous() {
        return Err(Error::invalid("normal equations output", format!("shape {}, expected {}", out.shape, system_shape(m, k, rows_per_partial))));
    }
    let partials = m.div_ceil(rows_per_partial);
    let source = || reduction_source(m, k, rows_per_partial, partials, gram);
    if whole_triangle(m, k, rows_per_partial, gram) {
        let kernel = ctx.kernel_entry(key, "whole_triangle", source)?;
        rec.dispatch(&kernel, buffers, flat_workgroups_of(partials, 8))?;
        let kernel = ctx.kernel_entry(key, "packed_tree", source)?;
        return rec.dispatch(&kernel, buffers, [(k * (k + 1) / 2 + k + 1).div_ceil(64), 1, 1]);
    }
    let kernel = ctx.kernel_entry(key, "partial_sums", source)?;
    rec.dispatch(&kernel, buffers, partial_sum_groups(k, partials))?;
    if partials > 1 {
        let kernel = ctx.kernel_entry(key, "tree", source)?;
        rec.dispatch(&kernel, buffers, [(k * k + k + 1).div_ceil(64), 1, 1])?;
    }
    Ok(())
}

/// [`record_normal_equations`]'s gram flavour, for the photometric pairs of one keyframe summed
/// per sample (`photometric::record_photometric_merged`): the rows are the keyframe's Jacobian
/// `basis` `[K, 1, H, W]` at the samples of the grid of spacing `step` (`m` = `res.len()` of
/// them), weighted by `wts` (W), with `res` = G / W and the cost's addend `extra` (D, the first
/// `m` values of the buffer): `H = sum W J J^T`, `g = sum G J`, cost `= sum (G^2 / W + D)`.
#[allow(clippy::too_many_arguments)]
pub fn record_normal_equations_gram(
    ctx: &GpuContext,
    rec: &mut Recorder,
    basis: &Tensor,
    res: &Tensor,
    wts: &Tensor,
    extra: &Tensor,
    step: u32,
    rows_per_partial: u32,
    out: &Tensor,
) -> Result<()> {
    let (k, h, w) = (basis.shape.n, basis.shape.h, basis.shape.w);
    if k == 0 || k > MAX_UNKNOWNS || basis.shape.c != 1 || !basis.is_contiguous() {
        return Err(Error::invalid("normal equations basis", format!("shape {}: expected [K, 1, H, W] with K in 1..={MAX_UNKNOWNS}", basis.shape)));
    }
    super::warp::check_grid_step("normal equations grid step", step, h, w)?;
    let (sw, sh) = super::warp::sample_grid(h, w, step);
    let m = sw * sh;
    if res.shape.numel() != m as usize || wts.shape.numel() != m as usize || extra.shape.numel() < m as usize {
        return Err(Error::invalid(
            "normal equations",
            format!("residuals {} / weights {} / cost addends {} for {m} samples", res.shape, wts.shape, extra.shape),
        ));
    }
    let grid = GramGrid { level_w: w, plane: h * w, step, sw };
    let key = format!("normal_equations_gram_m{m}_k{k}_r{rows_per_partial}_{w}x{h}_s{step}");
    record_reduction(ctx, rec, &key, m, k, rows_per_partial, Some(grid), &[basis, res, wts, out, extra])
}

/// Plain-Rust reference of [`record_normal_equations_gram`] (f64): `(H row-major, g, cost)` for
/// `basis` `[k, h, w]` and per-sample `res`, `wts`, `extra` on the grid of spacing `step`.
#[allow(clippy::too_many_arguments)]
pub fn normal_equations_gram_ref(
    basis: &[f32],
    res: &[f32],
    wts: &[f32],
    extra: &[f32],
    k: usize,
    h: usize,
    w: usize,
    step: usize,
) -> (Vec<f64>, Vec<f64>, f64) {
    let (sw, _) = super::warp::sample_grid(h as u32, w as u32, step as u32);
    let rows: Vec<f32> = (0..res.len())
        .flat_map(|r| {
            let (u, v) = (step / 2 + (r % sw as usize) * step, step / 2 + (r / sw as usize) * step);
            (0..k).map(move |c| basis[c * h * w + v * w + u])
        })
        .collect();
    let (h_mat, g, cost) = normal_equations_ref(&rows, res, wts, k);
    (h_mat, g, cost + extra[..res.len()].iter().map(|&d| d as f64).sum::<f64>())
}

/// Records the damped solve of the system in `system` (as [`record_normal_equations`] leaves it)
/// into `out` (`k + 1` values): `delta`, then 1.0 if the damped matrix was positive definite (else
/// 0.0, with `delta = 0`).
pub fn record_damped_solve(ctx: &GpuContext, rec: &mut Recorder, system: &Tensor, k: u32, lambda: f32, mu: f32, out: &Tensor) -> Result<()> {
    if k == 0 || k > MAX_UNKNOWNS {
        return Err(Error::invalid("damped solve", format!("{k} unknowns (1..={MAX_UNKNOWNS})")));
    }
    if system.shape.numel() < (k * k + k + 1) as usize {
        return Err(Error::invalid("damped solve", format!("system {} holds fewer than {k}x{k} + {k} + 1 values", system.shape)));
    }
    for (name, v) in [("damping lambda", lambda), ("damping mu", mu)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::invalid(name, format!("{v} must be finite and >= 0")));
        }
    }
    if out.shape.numel() != (k + 1) as usize || !out.is_contiguous() {
        return Err(Error::invalid("damped solve output", format!("shape {}, expected {} values", out.shape, k + 1)));
    }
    let work = Tensor::empty(ctx, Shape::new(1, 1, k, k));
    let (l, m) = (format!("{lambda:?}f"), format!("{mu:?}f"));
    let constants = Constants { values: &[("K", k)], typed: &[("LAMBDA", "f32", &l), ("MU", "f32", &m)] };
    let kernel = ctx.specialised_kernel("cholesky", "main", constants, || CHOLESKY_SRC.to_string())?;
    rec.dispatch(&kernel, &[system, &work, out], [1, 1, 1])
}

/// Plain-Rust reference of [`record_normal_equations`] (f64): `(H row-major, g, cost)`.
pub fn normal_equations_ref(jac: &[f32], res: &[f32], wts: &[f32], k: usize) -> (Vec<f64>, Vec<f64>, f64) {
    let mut h = vec![0.0f64; k * k];
    let mut g = vec![0.0f64; k];
    let mut cost = 0.0f64;
    for (r, (&e, &w)) in res.iter().zip(wts).enumerate() {
        cost += w as f64 * e as f64 * e as f64;
        let row = &jac[r * k..(r + 1) * k];
        for i in 0..k {
            let wi = w as f64 * row[i] as f64;
            for j in 0..k {
                h[i * k + j] += wi * row[j] as f64;
            }
            g[i] += wi * e as f64;
        }
    }
    (h, g, cost)
}

/// Plain-Rust reference of [`record_damped_solve`] (f64): `None` when the damped matrix is not
/// positive definite.
pub fn damped_solve_ref(h: &[f64], g: &[f64], k: usize, lambda: f64, mu: f64) -> Option<Vec<f64>> {
    let mut l = vec![0.0f64; k * k];
    let a = |i: usize, j: usize| if i == j { h[i * k + j] * (1.0 + lambda) + mu } else { h[i * k + j] };
    for j in 0..k {
        let d = a(j, j) - (0..j).map(|p| l[j * k + p] * l[j * k + p]).sum::<f64>();
        // NaN counts as not positive definite too.
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        l[j * k + j] = d.sqrt();
        for i in j + 1..k {
            l[i * k + j] = (a(i, j) - (0..j).map(|p| l[i * k + p] * l[j * k + p]).sum::<f64>()) / l[j * k + j];
        }
    }
    let mut y = vec![0.0f64; k];
    for i in 0..k {
        y[i] = (-g[i] - (0..i).map(|p| l[i * k + p] * y[p]).sum::<f64>()) / l[i * k + i];
    }
    let mut x = vec![0.0f64; k];
    for i in (0..k).rev() {
        x[i] = (y[i] - (i + 1..k).map(|p| l[p * k + i] * x[p]).sum::<f64>()) / l[i * k + i];
    }
    Some(x)
}
