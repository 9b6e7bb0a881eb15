// Frustum crop: for each pair k of (left, right) image boxes, the points in front of both
// cameras whose projections fall inside both boxes (bounds inclusive).
//
// The arithmetic is the contract of fusion::point_ops (the CPU twin), operation by operation,
// in f32. Products pass through `opaque`, an XOR with a runtime zero, so that no compiler can
// fuse a multiply and an add into an FMA (which rounds once instead of twice and would move
// boundary points in or out). The box test is division-free: x1*q2 <= q0 <= x2*q2.
//
// Two passes over the same bindings: pass 0 counts the hits of each pair; the host turns the
// counts into offsets; pass 1 writes each hit's point index into its pair's segment (in no
// particular order: the host sorts each segment).

struct Params {
    n_points: u32,
    n_pairs: u32,
    zero: u32,      // always 0; uniform, so the compiler cannot see it
    pass_index: u32,
}

@group(0) @binding(0) var<storage, read> points: array<vec4<f32>>;
// Row-major 3x4 LiDAR-to-image matrices: left at 0..12, right at 12..24.
@group(0) @binding(1) var<storage, read> mats: array<f32>;
// Pair k: left box at 2k, right box at 2k+1, each (x1, y1, x2, y2).
@group(0) @binding(2) var<storage, read> boxes: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> counts: array<atomic<u32>>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read_write> indices: array<u32>;
@group(0) @binding(6) var<uniform> params: Params;

fn opaque(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) ^ params.zero);
}

fn row(base: u32, p: vec4<f32>) -> f32 {
    let a = opaque(mats[base] * p.x);
    let b = opaque(mats[base + 1u] * p.y);
    let c = opaque(mats[base + 2u] * p.z);
    return ((a + b) + c) + mats[base + 3u];
}

fn inside(b: vec4<f32>, q: vec3<f32>) -> bool {
    return b.x * q.z <= q.x && q.x <= b.z * q.z && b.y * q.z <= q.y && q.y <= b.w * q.z;
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let stride = nwg.x * 256u;
    for (var i = gid.x; i < params.n_points; i += stride) {
        let p = points[i];
        let ql = vec3<f32>(row(0u, p), row(4u, p), row(8u, p));
        let qr = vec3<f32>(row(12u, p), row(16u, p), row(20u, p));
        if (!(ql.z > 0.0 && qr.z > 0.0)) {
            continue;
        }
        for (var k = 0u; k < params.n_pairs; k++) {
            if (inside(boxes[2u * k], ql) && inside(boxes[2u * k + 1u], qr)) {
                let slot = atomicAdd(&counts[k], 1u);
                if (params.pass_index == 1u) {
                    indices[offsets[k] + slot] = i;
                }
            }
        }
    }
}
