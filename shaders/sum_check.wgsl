// Driver self-check: sum n u32 values. Each workgroup reduces 256 x `per_thread` values in
// workgroup memory and adds its total to one atomic. Debian 12's Mesa 22 lavapipe silently
// dropped everything past the first 2^18 elements of large reductions; this catches drivers
// that miscompute so.

struct Params {
    n: u32,
    per_thread: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read> values: array<u32>;
@group(0) @binding(1) var<storage, read_write> total: atomic<u32>;
@group(0) @binding(2) var<uniform> params: Params;

var<workgroup> partial: array<u32, 256>;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    var s = 0u;
    let start = (wid.x * 256u + lid.x) * params.per_thread;
    for (var j = 0u; j < params.per_thread; j++) {
        let i = start + j;
        if (i < params.n) {
            s += values[i];
        }
    }
    partial[lid.x] = s;
    workgroupBarrier();
    for (var w = 128u; w > 0u; w >>= 1u) {
        if (lid.x < w) {
            partial[lid.x] += partial[lid.x + w];
        }
        workgroupBarrier();
    }
    if (lid.x == 0u) {
        atomicAdd(&total, partial[0]);
    }
}
