// Ball query (PointNet++, mmcv's ball_query): for each centre, the first nsample point indices
// of its batch element, in index order, with d2 == 0 || (min_r2 <= d2 && d2 < max_r2); the first
// hit fills every slot (so unused slots repeat it); a centre without hits gets zeros.
//
// One invocation per centre (grid stride beyond the dispatch). Distances follow the CPU twin's
// f32 arithmetic (fusion::sampling); products pass through `opaque` so that no multiply-add is
// fused into an FMA.

//
// Two launchers: gpu::GpuSamplingOps (its own buffers) and models::point_kernels (Burn's
// tensors, through cubecl, which binds storage buffers only: hence the params in one). Every
// binding is read_write: cubecl may place two tensors in one wgpu buffer, and wgpu refuses a
// buffer bound read-only and read-write in one dispatch.
struct Params {
    batch: u32,
    n: u32,
    m: u32,
    nsample: u32,
    min_r2: f32,    // min_radius * min_radius, rounded to f32 on the host
    max_r2: f32,
    zero: u32,      // always 0; a buffer value, so the compiler cannot see it
    total: u32,     // batch * m
}

@group(0) @binding(0) var<storage, read_write> points: array<f32>;         // [B, N, 3]
@group(0) @binding(1) var<storage, read_write> centres: array<f32>;        // [B, M, 3]
@group(0) @binding(2) var<storage, read_write> out_idx: array<u32>;  // [B, M, nsample]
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
    let n = params.n;
    let ns = params.nsample;
    for (var i = gid.x; i < params.total; i += stride) {
        let b = i / params.m;
        let c = vec3<f32>(centres[3u * i], centres[3u * i + 1u], centres[3u * i + 2u]);
        let pbase = b * n * 3u;
        let obase = i * ns;
        var cnt = 0u;
        for (var k = 0u; k < n; k++) {
            let q = pbase + 3u * k;
            let d2 = dist2(c, vec3<f32>(points[q], points[q + 1u], points[q + 2u]));
            if (d2 == 0.0 || (d2 >= params.min_r2 && d2 < params.max_r2)) {
                if (cnt == 0u) {
                    for (var l = 0u; l < ns; l++) {
                        out_idx[obase + l] = k;
                    }
                }
                out_idx[obase + cnt] = k;
                cnt += 1u;
                if (cnt >= ns) {
                    break;
                }
            }
        }
        if (cnt == 0u) {
            for (var l = 0u; l < ns; l++) {
                out_idx[obase + l] = 0u;
            }
        }
    }
}
