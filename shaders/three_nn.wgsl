// Three nearest neighbours (PointNet++, mmcv's three_nn): for each unknown point, the squared
// distances and indices of the 3 nearest known points of its batch element, nearest first, by a
// scan in index order with strict `<` (of equal distances the lower index comes first).
//
// One invocation per unknown point (grid stride beyond the dispatch). Output per point: 3
// distances (as bits), then 3 indices. Slots never filled (fewer than 3 known points) keep the
// start value 3e38, larger than any distance of accepted inputs (|coordinate| <= 1e18); each
// launcher turns it into +inf (mmcv's 1e40 in f32) with index 0. Distances follow the CPU twin's f32
// arithmetic (fusion::sampling); products pass through `opaque` so that no FMA is fused.

//
// Two launchers: gpu::GpuSamplingOps (its own buffers) and models::point_kernels (Burn's
// tensors, through cubecl, which binds storage buffers only: hence the params in one). Every
// binding is read_write: cubecl may place two tensors in one wgpu buffer, and wgpu refuses a
// buffer bound read-only and read-write in one dispatch.
struct Params {
    batch: u32,
    n: u32,         // unknown points per batch element
    m: u32,         // known points per batch element
    zero: u32,      // always 0; a buffer value, so the compiler cannot see it
    total: u32,     // batch * n
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read_write> unknown: array<f32>;    // [B, N, 3]
@group(0) @binding(1) var<storage, read_write> known: array<f32>;      // [B, M, 3]
@group(0) @binding(2) var<storage, read_write> out: array<u32>;  // [B, N, 6]
@group(0) @binding(3) var<storage, read_write> params: Params;

fn opaque(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) ^ params.zero);
}

fn dist2(a: vec3<f32>, b: vec3<f32>) -> f32 {
    let d = a - b;
    return (opaque(d.x * d.x) + opaque(d.y * d.y)) + opaque(d.z * d.z);
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let stride = nwg.x * 256u;
    let m = params.m;
    for (var i = gid.x; i < params.total; i += stride) {
        let b = i / params.n;
        let u = vec3<f32>(unknown[3u * i], unknown[3u * i + 1u], unknown[3u * i + 2u]);
        let kbase = b * m * 3u;
        var d1 = 3e38;
        var d2 = 3e38;
        var d3 = 3e38;
        var i1 = 0u;
        var i2 = 0u;
        var i3 = 0u;
        for (var k = 0u; k < m; k++) {
            let q = kbase + 3u * k;
            let d = dist2(u, vec3<f32>(known[q], known[q + 1u], known[q + 2u]));
            if (d < d1) {
                d3 = d2;
                i3 = i2;
                d2 = d1;
                i2 = i1;
                d1 = d;
                i1 = k;
            } else if (d < d2) {
                d3 = d2;
                i3 = i2;
                d2 = d;
                i2 = k;
            } else if (d < d3) {
                d3 = d;
                i3 = k;
            }
        }
        let o = 6u * i;
        out[o] = bitcast<u32>(d1);
        out[o + 1u] = bitcast<u32>(d2);
        out[o + 2u] = bitcast<u32>(d3);
        out[o + 3u] = i1;
        out[o + 4u] = i2;
        out[o + 5u] = i3;
    }
}
