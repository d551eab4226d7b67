// Synthetic-scene ray caster (src/synth/raycast.rs holds its plain-Rust reference, rule for rule).
// One invocation per pixel of a W x H pinhole camera (pixel centres at integer coordinates). The ray
// direction in the camera frame is ((x - cx) / fx, (y - cy) / fy, 1), so the hit distance along it is
// the depth (camera z) itself. Outputs, planar [4, H, W]:
//   0: depth in metres (0 = no hit), 1: linear radiance, 2: |cos| of the incidence angle,
//   3: index of the primitive hit (-1 = none).
// Constants: W, H, TEX_SIZE (texels per side of each square texture).

// Primitive i = 6 vec4: (kind, texture, texture scale m, albedo), (centre, 0), the three rows of the
// world-to-local rotation M (local = M (x - centre)), (half extents, 0).
// Kinds: 0 = room (a box seen from inside), 1 = box, 2 = capped cylinder along local y
// (half extents = radius, half height), 3 = sphere (radius).
@group(0) @binding(0) var<storage, read> prims: array<vec4<f32>>;
// Light k: (world position, intensity).
@group(0) @binding(1) var<storage, read> lights: array<vec4<f32>>;
// Textures [count, TEX_SIZE, TEX_SIZE], values in [0, 1], repeating.
@group(0) @binding(2) var<storage, read> textures: array<f32>;
// Frame: primitive count, light count, ambient, -, fx, fy, cx, cy, R_wc row-major (9), t_wc (3).
@group(0) @binding(3) var<storage, read> frame: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const EPS: f32 = 1e-4;
const FAR: f32 = 1e30;

struct Hit {
    t: f32,
    prim: i32,
    local_p: vec3<f32>,
    local_n: vec3<f32>,
}

// Avoids a division by an exact zero (whose result WGSL leaves to the implementation).
fn safe_dir(d: vec3<f32>) -> vec3<f32> {
    return select(d, select(vec3<f32>(-1e-12), vec3<f32>(1e-12), d >= vec3<f32>(0.0)), abs(d) < vec3<f32>(1e-12));
}

// Distance along d (local frame) to primitive `i`'s surface, or FAR; sets the local normal (facing the
// ray's origin side for solids, inward for the room).
fn intersect(i: u32, o: vec3<f32>, d: vec3<f32>, n: ptr<function, vec3<f32>>) -> f32 {
    let kind = u32(prims[6u * i].x);
    let h = prims[6u * i + 5u].xyz;
    if (kind <= 1u) {
        let dd = safe_dir(d);
        let t1 = (-h - o) / dd;
        let t2 = (h - o) / dd;
        let tn = min(t1, t2);
        let tf = max(t1, t2);
        let t_near = max(max(tn.x, tn.y), tn.z);
        let t_far = min(min(tf.x, tf.y), tf.z);
        if (t_near > t_far) {
            return FAR;
        }
        if (kind == 1u) {
            if (t_near <= EPS) {
                return FAR;
            }
            // The entering face: the axis whose near plane is the last crossed.
            if (tn.x >= tn.y && tn.x >= tn.z) {
                *n = vec3<f32>(-sign(dd.x), 0.0, 0.0);
            } else if (tn.y >= tn.z) {
                *n = vec3<f32>(0.0, -sign(dd.y), 0.0);
            } else {
                *n = vec3<f32>(0.0, 0.0, -sign(dd.z));
            }
            return t_near;
        }
        if (t_far <= EPS) {
            return FAR;
        }
        // Room: the leaving face, normal pointing back inside.
        if (tf.x <= tf.y && tf.x <= tf.z) {
            *n = vec3<f32>(-sign(dd.x), 0.0, 0.0);
        } else if (tf.y <= tf.z) {
            *n = vec3<f32>(0.0, -sign(dd.y), 0.0);
        } else {
            *n = vec3<f32>(0.0, 0.0, -sign(dd.z));
        }
        return t_far;
    }
    if (kind == 2u) {
        let r = h.x;
        let hh = h.y;
        var best = FAR;
        let a = d.x * d.x + d.z * d.z;
        if (a > 1e-20) {
            let b = o.x * d.x + o.z * d.z;
            let c = o.x * o.x + o.z * o.z - r * r;
            let disc = b * b - a * c;
            if (disc >= 0.0) {
                let t = (-b - sqrt(disc)) / a;
                let y = o.y + t * d.y;
                if (t > EPS && abs(y) <= hh) {
                    best = t;
                    *n = vec3<f32>(o.x + t * d.x, 0.0, o.z + t * d.z) / r;
                }
            }
        }
        if (abs(d.y) > 1e-20) {
            let cap = select(hh, -hh, d.y > 0.0); // the cap facing the ray
            let t = (cap - o.y) / d.y;
            let x = o.x + t * d.x;
            let z = o.z + t * d.z;
            if (t > EPS && t < best && x * x + z * z <= r * r) {
                best = t;
                *n = vec3<f32>(0.0, sign(cap), 0.0);
            }
        }
        return best;
    }
    // Sphere.
    let r = h.x;
    let a = dot(d, d);
    let b = dot(o, d);
    let c = dot(o, o) - r * r;
    let disc = b * b - a * c;
    if (disc < 0.0) {
        return FAR;
    }
    let t = (-b - sqrt(disc)) / a;
    if (t <= EPS) {
        return FAR;
    }
    *n = (o + t * d) / r;
    return t;
}

fn to_local(i: u32, x: vec3<f32>) -> vec3<f32> {
    let m0 = prims[6u * i + 2u].xyz;
    let m1 = prims[6u * i + 3u].xyz;
    let m2 = prims[6u * i + 4u].xyz;
    return vec3<f32>(dot(m0, x), dot(m1, x), dot(m2, x));
}

fn to_world(i: u32, v: vec3<f32>) -> vec3<f32> {
    return prims[6u * i + 2u].xyz * v.x + prims[6u * i + 3u].xyz * v.y + prims[6u * i + 4u].xyz * v.z;
}

fn nearest(o: vec3<f32>, d: vec3<f32>, count: u32) -> Hit {
    var hit = Hit(FAR, -1, vec3<f32>(0.0), vec3<f32>(0.0));
    for (var i = 0u; i < count; i++) {
        let c = prims[6u * i + 1u].xyz;
        let lo = to_local(i, o - c);
        let ld = to_local(i, d);
        var n = vec3<f32>(0.0);
        let t = intersect(i, lo, ld, &n);
        if (t < hit.t) {
            hit = Hit(t, i32(i), lo + t * ld, n);
        }
    }
    return hit;
}

// Whether any primitive but the room blocks the segment o -> o + d (t in (0, 1)).
fn occluded(o: vec3<f32>, d: vec3<f32>, count: u32) -> bool {
    for (var i = 0u; i < count; i++) {
        if (u32(prims[6u * i].x) == 0u) {
            continue;
        }
        let c = prims[6u * i + 1u].xyz;
        var n = vec3<f32>(0.0);
        let t = intersect(i, to_local(i, o - c), to_local(i, d), &n);
        if (t < 1.0) {
            return true;
        }
    }
    return false;
}

// Texture coordinates (metres on the surface) of a local hit point.
fn surface_uv(kind: u32, p: vec3<f32>, n: vec3<f32>, h: vec3<f32>) -> vec2<f32> {
    if (kind <= 1u) {
        let an = abs(n);
        if (an.x >= an.y && an.x >= an.z) {
            return p.zy;
        }
        if (an.y >= an.z) {
            return p.xz;
        }
        return p.xy;
    }
    if (kind == 2u && abs(n.y) > 0.5) {
        return p.xz;
    }
    return vec2<f32>(atan2(p.z, p.x) * h.x, p.y);
}

fn texel(tex: u32, x: i32, y: i32) -> f32 {
    let s = i32(TEX_SIZE);
    let xi = ((x % s) + s) % s;
    let yi = ((y % s) + s) % s;
    return textures[(tex * TEX_SIZE + u32(yi)) * TEX_SIZE + u32(xi)];
}

// Bilinear, repeating; `uv` in texels.
fn sample_texture(tex: u32, uv: vec2<f32>) -> f32 {
    let f = floor(uv);
    let a = uv - f;
    let x = i32(f.x);
    let y = i32(f.y);
    let top = mix(texel(tex, x, y), texel(tex, x + 1, y), a.x);
    let bottom = mix(texel(tex, x, y + 1), texel(tex, x + 1, y + 1), a.x);
    return mix(top, bottom, a.y);
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= W || gid.y >= H) {
        return;
    }
    let count = u32(frame[0]);
    let light_count = u32(frame[1]);
    let ambient = frame[2];
    let dc = vec3<f32>((f32(gid.x) - frame[6]) / frame[4], (f32(gid.y) - frame[7]) / frame[5], 1.0);
    let r0 = vec3<f32>(frame[8], frame[9], frame[10]);
    let r1 = vec3<f32>(frame[11], frame[12], frame[13]);
    let r2 = vec3<f32>(frame[14], frame[15], frame[16]);
    let origin = vec3<f32>(frame[17], frame[18], frame[19]);
    let dir = vec3<f32>(dot(r0, dc), dot(r1, dc), dot(r2, dc));

    let hit = nearest(origin, dir, count);
    let px = gid.y * W + gid.x;
    let plane = W * H;
    if (hit.prim < 0) {
        out[px] = 0.0;
        out[plane + px] = 0.0;
        out[2u * plane + px] = 0.0;
        out[3u * plane + px] = -1.0;
        return;
    }
    let i = u32(hit.prim);
    let material = prims[6u * i];
    let kind = u32(material.x);
    let normal = normalize(to_world(i, hit.local_n));
    let point = origin + hit.t * dir;
    let view = normalize(dir);
    let cos_incidence = abs(dot(normal, view));

    // Lambertian: ambient plus unshadowed point lights with 1/r^2 fall-off.
    var shade = ambient;
    let lifted = point + normal * 1e-3;
    for (var k = 0u; k < light_count; k++) {
        let l = lights[k];
        let to_light = l.xyz - lifted;
        let dist2 = dot(to_light, to_light);
        let lambert = dot(normal, to_light) / sqrt(dist2);
        if (lambert > 0.0 && !occluded(lifted, to_light, count)) {
            shade += l.w * lambert / dist2;
        }
    }
    let uv = surface_uv(kind, hit.local_p, hit.local_n, prims[6u * i + 5u].xyz) / material.z * f32(TEX_SIZE);
    let albedo = material.w * sample_texture(u32(material.y), uv);

    out[px] = hit.t;
    out[plane + px] = albedo * shade;
    out[2u * plane + px] = cos_incidence;
    out[3u * plane + px] = f32(i);
}
