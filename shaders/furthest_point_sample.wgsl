// Farthest point sampling (PointNet++, mmcv's furthest_point_sample): per batch element, the
// first index is 0; each step takes the point whose smallest squared distance to the chosen set
// (starting from 1e10) is largest.
//
// One workgroup per batch element (looping over batch elements beyond the dispatch), looping
// over the npoint steps. Ties are resolved as mmcv's CUDA block resolves them, which the CPU twin
// (fusion::sampling) spells out: `block` logical threads (2^floor(log2 N), at most 1024), thread
// t scanning k = t, t + block, ... and keeping its first strict maximum, then a tree reduction
// in which slot s keeps its candidate unless slot s + h is strictly larger. The 256 invocations
// play the logical threads lid, lid + 256, lid + 512, lid + 768.
//
// Distances follow the CPU twin's f32 arithmetic; products pass through `opaque` (an XOR with a
// runtime zero) so that no multiply-add is fused into an FMA.

//
// Two launchers: gpu::GpuSamplingOps (its own buffers) and models::point_kernels (Burn's
// tensors, through cubecl, which binds storage buffers only: hence the params in one). Every
// binding is read_write: cubecl may place two tensors in one wgpu buffer, and wgpu refuses a
// buffer bound read-only and read-write in one dispatch.
struct Params {
    batch: u32,
    n: u32,
    npoint: u32,
    block: u32,
    zero: u32,      // always 0; a buffer value, so the compiler cannot see it
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read_write> points: array<f32>;         // [B, N, 3]
@group(0) @binding(1) var<storage, read_write> temp: array<f32>;     // [B, N]
@group(0) @binding(2) var<storage, read_write> out_idx: array<u32>;  // [B, npoint]
@group(0) @binding(3) var<storage, read_write> params: Params;

var<workgroup> best: array<f32, 1024>;
var<workgroup> best_i: array<u32, 1024>;

fn opaque(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) ^ params.zero);
}

fn dist2(a: vec3<f32>, b: vec3<f32>) -> f32 {
    let d = a - b;
    return (opaque(d.x * d.x) + opaque(d.y * d.y)) + opaque(d.z * d.z);
}

fn point(base: u32, k: u32) -> vec3<f32> {
    let i = base + 3u * k;
    return vec3<f32>(points[i], points[i + 1u], points[i + 2u]);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let n = params.n;
    let t = params.block;
    for (var b = wid.x; b < params.batch; b += nwg.x) {
        let pbase = b * n * 3u;
        let tbase = b * n;
        let obase = b * params.npoint;
        if (lid.x == 0u) {
            out_idx[obase] = 0u;
        }
        var old = 0u;
        for (var j = 1u; j < params.npoint; j++) {
            let p = point(pbase, old);
            for (var r = 0u; r < 4u; r++) {
                let lt = lid.x + 256u * r;
                if (lt < t) {
                    var bv = -1.0;
                    var bi = 0u;
                    // Logical thread lt always owns the same k: temp needs no barrier.
                    for (var k = lt; k < n; k += t) {
                        let d = dist2(point(pbase, k), p);
                        let prev = select(temp[tbase + k], 1e10, j == 1u);
                        let d2 = min(d, prev);
                        temp[tbase + k] = d2;
                        if (d2 > bv) {
                            bv = d2;
                            bi = k;
                        }
                    }
                    best[lt] = bv;
                    best_i[lt] = bi;
                }
            }
            workgroupBarrier();
            for (var h = t / 2u; h >= 1u; h = h / 2u) {
                for (var r = 0u; r < 4u; r++) {
                    let s = lid.x + 256u * r;
                    if (s < h) {
                        let v2 = best[s + h];
                        if (v2 > best[s]) {
                            best[s] = v2;
                            best_i[s] = best_i[s + h];
                        }
                    }
                }
                workgroupBarrier();
            }
            old = best_i[0];
            // Everyone has read slot 0 before the next step overwrites it.
            workgroupBarrier();
            if (lid.x == 0u) {
                out_idx[obase + j] = old;
            }
        }
    }
}
