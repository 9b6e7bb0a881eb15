//! Hard voxelization on the host, with mmcv's CPU semantics (`hard_voxelize_forward_cpu`):
//! points visited in order; a point's cell is floor((p - min) / size) per axis in f32, the point
//! is dropped if any axis is outside [0, grid); a new cell becomes the next pillar while fewer
//! than `max_voxels` exist (later cells are dropped); a pillar keeps its first `max_points`
//! points; the padding is zeros. Coordinates are (z, y, x), pillars in order of first appearance.

/// The pillars of one sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Voxels {
    /// [V, max_points, 4] point features, zero-padded.
    pub features: Vec<f32>,
    /// [V] points in each pillar (1..=max_points).
    pub num_points: Vec<i32>,
    /// [V] (z, y, x) cell of each pillar.
    pub coors: Vec<[i32; 3]>,
    /// Points per pillar slot (the middle dimension of `features`).
    pub max_points: usize,
}

impl Voxels {
    pub fn len(&self) -> usize {
        self.num_points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.num_points.is_empty()
    }
}

/// mmcv's hard voxelization of `points` (x, y, z, r).
pub fn hard_voxelize(
    points: &[[f32; 4]],
    voxel_size: [f32; 3],
    range: [f32; 6],
    max_points: usize,
    max_voxels: usize,
) -> Voxels {
    let mut grid = [0i32; 3];
    for i in 0..3 {
        grid[i] = ((range[3 + i] - range[i]) / voxel_size[i]).round() as i32;
    }
    let (gx, gy, gz) = (grid[0].max(0) as usize, grid[1].max(0) as usize, grid[2].max(0) as usize);
    let mut cell_to_voxel = vec![-1i32; gx * gy * gz];
    let mut out = Voxels { features: Vec::new(), num_points: Vec::new(), coors: Vec::new(), max_points };
    for p in points {
        let mut c = [0i32; 3];
        let mut inside = true;
        for j in 0..3 {
            let v = ((p[j] - range[j]) / voxel_size[j]).floor();
            // NaN and values beyond i32 fail the range test below as in mmcv (as-casts saturate)
            let cj = if v.is_nan() { -1 } else { v as i32 };
            if cj < 0 || cj >= grid[j] {
                inside = false;
                break;
            }
            c[j] = cj;
        }
        if !inside {
            continue;
        }
        let cell = (c[2] as usize * gy + c[1] as usize) * gx + c[0] as usize;
        let mut idx = cell_to_voxel[cell];
        if idx == -1 {
            if out.num_points.len() >= max_voxels {
                continue;
            }
            idx = out.num_points.len() as i32;
            cell_to_voxel[cell] = idx;
            out.num_points.push(0);
            out.coors.push([c[2], c[1], c[0]]);
            out.features.extend(std::iter::repeat(0.0).take(max_points * 4));
        }
        let v = idx as usize;
        let n = out.num_points[v] as usize;
        if n < max_points {
            let at = (v * max_points + n) * 4;
            out.features[at..at + 4].copy_from_slice(p);
            out.num_points[v] += 1;
        }
    }
    out
}

/// The PFN input [V, max_points, 10] as mmdet3d's `PillarFeatureNet.forward` builds it, padded
/// slots zeroed. Channels: points (4) | f_cluster (3) | f_center (3); with `legacy` the first
/// three channels are ALSO replaced by f_center (mmdet3d writes f_center into a view of the
/// points), giving [x-xc, y-yc, z-zc, r, x-xm, y-ym, z-zm, x-xc, y-yc, z-zc].
pub fn pillar_features(vox: &Voxels, voxel_size: [f32; 3], range: [f32; 6], legacy: bool) -> Vec<f32> {
    let m = vox.max_points;
    let mut out = vec![0.0f32; vox.len() * m * 10];
    // offsets as mmdet3d: python doubles, applied to f32 tensors as f32 scalars
    let off = [
        (voxel_size[0] as f64 / 2.0 + range[0] as f64) as f32,
        (voxel_size[1] as f64 / 2.0 + range[1] as f64) as f32,
        (voxel_size[2] as f64 / 2.0 + range[2] as f64) as f32,
    ];
    for v in 0..vox.len() {
        let pts = &vox.features[v * m * 4..(v + 1) * m * 4];
        let n = vox.num_points[v];
        // mean over all slots (the padding is zeros) divided by the count, as mmdet3d
        let mut mean = [0.0f32; 3];
        for k in 0..3 {
            let mut s = 0.0f32;
            for i in 0..m {
                s += pts[i * 4 + k];
            }
            mean[k] = s / n as f32;
        }
        let [cz, cy, cx] = vox.coors[v];
        let centre = [
            cx as f32 * voxel_size[0] + off[0],
            cy as f32 * voxel_size[1] + off[1],
            cz as f32 * voxel_size[2] + off[2],
        ];
        for i in 0..(n.max(0) as usize).min(m) {
            let p = &pts[i * 4..i * 4 + 4];
            let o = &mut out[(v * m + i) * 10..(v * m + i + 1) * 10];
            for k in 0..3 {
                let fc = p[k] - centre[k];
                o[k] = if legacy { fc } else { p[k] };
                o[4 + k] = p[k] - mean[k];
                o[7 + k] = fc;
            }
            o[3] = p[3];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_caps_and_range() {
        let vs = [1.0, 1.0, 4.0];
        let r = [0.0, 0.0, -2.0, 4.0, 4.0, 2.0];
        let pts = [
            [0.5, 0.5, 0.0, 1.0],  // cell (0,0)
            [3.5, 0.5, 0.0, 2.0],  // cell (3,0)
            [0.6, 0.6, 0.0, 3.0],  // (0,0) again
            [4.0, 0.5, 0.0, 4.0],  // x == max: dropped
            [-0.1, 0.5, 0.0, 5.0], // x < min: dropped
            [0.7, 0.7, 0.0, 6.0],  // (0,0) third: over max_points 2
            [1.5, 2.5, 1.9, 7.0],  // (1,2): over max_voxels 2
        ];
        let v = hard_voxelize(&pts, vs, r, 2, 2);
        assert_eq!(v.num_points, vec![2, 1]);
        assert_eq!(v.coors, vec![[0, 0, 0], [0, 0, 3]]);
        assert_eq!(&v.features[0..8], &[0.5, 0.5, 0.0, 1.0, 0.6, 0.6, 0.0, 3.0]);
        assert_eq!(&v.features[8..12], &[3.5, 0.5, 0.0, 2.0]);
        assert_eq!(&v.features[12..16], &[0.0; 4]);
    }

    #[test]
    fn legacy_channels() {
        let vs = [1.0, 1.0, 4.0];
        let r = [0.0, 0.0, -2.0, 4.0, 4.0, 2.0];
        let v = hard_voxelize(&[[0.25, 0.5, 1.0, 9.0], [0.75, 0.5, 0.0, 8.0]], vs, r, 3, 10);
        let f = pillar_features(&v, vs, r, true);
        // centre (0.5, 0.5, 0.0), mean (0.5, 0.5, 0.5)
        assert_eq!(&f[0..10], &[-0.25, 0.0, 1.0, 9.0, -0.25, 0.0, 0.5, -0.25, 0.0, 1.0]);
        assert_eq!(&f[20..30], &[0.0; 10]);
        let f = pillar_features(&v, vs, r, false);
        assert_eq!(&f[10..20], &[0.75, 0.5, 0.0, 8.0, 0.25, 0.0, -0.5, 0.25, 0.0, 0.0]);
    }
}
