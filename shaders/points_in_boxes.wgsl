// Points in rotated 3D boxes (LiDAR frame, bottom centre): per box the number of points inside,
// per point the index of the first box holding it (or -1). Bounds inclusive.
//
// The arithmetic is the contract of fusion::point_ops (the CPU twin) in f32; products pass
// through `opaque` so that no multiply-add is fused into an FMA.

struct Params {
    n_points: u32,
    n_boxes: u32,
    zero: u32,      // always 0; uniform, so the compiler cannot see it
    _pad: u32,
}

// Box m: (cx, cy, z0, z1) at 2m, (half length, half width, cos yaw, sin yaw) at 2m+1.
@group(0) @binding(0) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> boxes: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> counts: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read_write> first_box: array<i32>;
@group(0) @binding(4) var<uniform> params: Params;

fn opaque(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) ^ params.zero);
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let stride = nwg.x * 256u;
    for (var i = gid.x; i < params.n_points; i += stride) {
        let p = points[i];
        var first = -1;
        for (var m = 0u; m < params.n_boxes; m++) {
            let a = boxes[2u * m];
            let b = boxes[2u * m + 1u];
            let dx = p.x - a.x;
            let dy = p.y - a.y;
            let lx = opaque(dx * b.z) + opaque(dy * b.w);
            let ly = opaque(dy * b.z) - opaque(dx * b.w);
            if (abs(lx) <= b.x && abs(ly) <= b.y && p.z >= a.z && p.z <= a.w) {
                atomicAdd(&counts[m], 1u);
                if (first < 0) {
                    first = i32(m);
                }
            }
        }
        first_box[i] = first;
    }
}
