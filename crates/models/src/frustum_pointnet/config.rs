//! Every number of the released Frustum PointNet localizer (the release's
//! `src/model_configs/frustum_pointnet.py`), so a tiny test model and the released one are the
//! same code. Channel counts that follow from others (the MLPs' input widths) are derived, not
//! configured: a checkpoint of another shape is then a load error that names the tensor.

use serde::{Deserialize, Serialize};

/// One set-abstraction level of a PointNet++ backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaLevel {
    /// Centres chosen by farthest point sampling; `None` groups all points into one (mmcv's
    /// `GroupAll`, whose xyz are NOT centred).
    pub npoint: Option<usize>,
    /// One ball query + shared MLP per scale (one scale: SSG; several: MSG). For a group-all
    /// level, `radius` and `nsample` are unused.
    pub scales: Vec<SaScale>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaScale {
    pub radius: f32,
    pub nsample: usize,
    /// Output widths of the MLP's 1x1 convs (the input width is 3 + the level's features).
    pub mlp: Vec<usize>,
}

impl SaLevel {
    /// Output feature width: the scales' last widths, concatenated.
    pub fn out_channels(&self) -> usize {
        self.scales.iter().map(|s| s.mlp.last().copied().unwrap_or(0)).sum()
    }
}

/// Configuration of the localizer. Deserialising fills absent keys with the release's values
/// ([`FrustumPointNetConfig::release`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrustumPointNetConfig {
    /// Point features after x, y, z: intensity and the Gaussian mask channel L.
    pub in_features: usize,
    /// Classes of the one-hot vector (0 Pedestrian, 1 Cyclist, 2 Car).
    pub num_classes: usize,
    /// Most points of a frustum fed to the segmentation net (the release's `max_num_points_seg`,
    /// which caps BOTH stages; its `max_num_points` and `sample_seg_points` are never read).
    pub max_points: usize,
    /// Fewest points drawn for the box net (the release's `min_num_points_seg`).
    pub min_seg_points: usize,
    /// Segmentation backbone (PointNet2SAMSG).
    pub seg_sa: Vec<SaLevel>,
    /// Feature propagation levels, from the coarsest (output widths; inputs are derived).
    pub seg_fp: Vec<Vec<usize>>,
    /// `pre_seg_conv` width.
    pub seg_channels: usize,
    /// Dropout before `conv_seg` (training only).
    pub seg_dropout: f64,
    /// T-Net: conv1..conv3 widths, then fc1, fc2 widths.
    pub tnet_convs: [usize; 3],
    pub tnet_fcs: [usize; 2],
    /// Box estimation backbone (PointNet2SASSG, convs without bias).
    pub box_sa: Vec<SaLevel>,
    /// `fc_layers` widths (Linear + BN1d + ReLU each).
    pub box_fc: Vec<usize>,
    /// Size clusters (l, w, h) per class.
    pub anchors: Vec<[f32; 3]>,
    /// Heading bin centres. The release's list is rounded (-3.14, -2.617, ...), and its
    /// checkpoints learned residuals to exactly these values.
    pub headings: Vec<f32>,
    /// BatchNorm epsilon and momentum (PyTorch's defaults in the release).
    pub norm_eps: f64,
    pub norm_momentum: f64,
    /// Seed of the two random point draws at inference (a fixed seed: the same frame gives the
    /// same boxes).
    pub seed: u64,
}

impl Default for FrustumPointNetConfig {
    fn default() -> Self {
        Self::release()
    }
}

fn level(npoint: Option<usize>, scales: &[(f32, usize, &[usize])]) -> SaLevel {
    SaLevel {
        npoint,
        scales: scales.iter().map(|&(radius, nsample, mlp)| SaScale { radius, nsample, mlp: mlp.to_vec() }).collect(),
    }
}

impl FrustumPointNetConfig {
    /// The released localizer (1,885,868 parameters).
    pub fn release() -> Self {
        FrustumPointNetConfig {
            in_features: 2,
            num_classes: 3,
            max_points: 128,
            min_seg_points: 16,
            seg_sa: vec![
                level(Some(128), &[(0.2, 32, &[32, 32, 64]), (0.4, 64, &[64, 64, 128]), (0.8, 128, &[64, 96, 128])]),
                level(Some(32), &[(0.4, 64, &[64, 64, 128]), (0.8, 64, &[128, 128, 256]), (1.6, 128, &[128, 128, 256])]),
                level(None, &[(0.0, 0, &[128, 256, 1024])]),
            ],
            seg_fp: vec![vec![128, 128], vec![128, 128], vec![128, 128]],
            seg_channels: 128,
            seg_dropout: 0.3,
            tnet_convs: [64, 128, 256],
            tnet_fcs: [256, 128],
            box_sa: vec![
                level(Some(32), &[(0.2, 32, &[64, 64, 128])]),
                level(Some(16), &[(0.4, 16, &[128, 128, 256])]),
                level(None, &[(0.0, 0, &[256, 256, 512])]),
            ],
            box_fc: vec![512, 256],
            anchors: vec![[0.8, 0.6, 1.73], [1.76, 0.6, 1.73], [3.9, 1.6, 1.56]],
            headings: vec![-3.14, -2.617, -2.093, -1.57, -1.046, -0.523, 0.0, 0.523, 1.046, 1.57, 2.093, 2.617],
            norm_eps: 1e-5,
            norm_momentum: 0.1,
            seed: 0,
        }
    }

    /// A narrow network of the release's layout (tests: same code paths, fewer FLOPs).
    pub fn tiny() -> Self {
        let mut c = Self::release();
        c.max_points = 64;
        c.seg_sa = vec![
            level(Some(32), &[(0.2, 8, &[8, 8, 16]), (0.4, 16, &[8, 16, 16])]),
            level(Some(8), &[(0.4, 8, &[16, 16, 32]), (0.8, 16, &[16, 16, 32])]),
            level(None, &[(0.0, 0, &[32, 32, 64])]),
        ];
        c.seg_fp = vec![vec![32, 32], vec![32, 32], vec![32, 32]];
        c.seg_channels = 32;
        c.tnet_convs = [16, 16, 32];
        c.tnet_fcs = [32, 16];
        c.box_sa = vec![
            level(Some(16), &[(0.2, 8, &[16, 16, 32])]),
            level(Some(8), &[(0.4, 8, &[32, 32, 64])]),
            level(None, &[(0.0, 0, &[64, 64, 64])]),
        ];
        c.box_fc = vec![64, 32];
        c
    }

    /// The multiply-add FLOPs (2 per product) of one frustum's forward: every 1x1 conv and
    /// linear, with `n` points per frustum and `s` points drawn for the box net. BatchNorm, ReLU
    /// and the max-pools are left out (a few FLOPs per value against tens to hundreds per
    /// product row). A training step is about three times this per frustum: each product's
    /// backward is two products of its size (the input's gradient and the weight's).
    pub fn forward_flops(&self, n: usize, s: usize) -> f64 {
        let mlp = |rows: usize, cin: usize, widths: &[usize]| -> f64 {
            let mut c = cin;
            widths.iter().map(|&w| { let f = 2.0 * rows as f64 * (c * w) as f64; c = w; f }).sum()
        };
        // a PointNet++ backbone on `n` points with `feats` features: FLOPs and points per level
        let backbone = |levels: &[SaLevel], n: usize, feats: usize| -> (f64, Vec<(usize, usize)>) {
            let (mut flops, mut pts, mut c) = (0.0, n, feats);
            let mut sizes = vec![(pts, c)];
            for lv in levels {
                match lv.npoint {
                    Some(np) => flops += lv.scales.iter().map(|sc| mlp(np * sc.nsample, c + 3, &sc.mlp)).sum::<f64>(),
                    None => flops += lv.scales.iter().map(|sc| mlp(pts, c + 3, &sc.mlp)).sum::<f64>(),
                }
                pts = lv.npoint.unwrap_or(1);
                c = lv.out_channels();
                sizes.push((pts, c));
            }
            (flops, sizes)
        };
        let (seg, sizes) = backbone(&self.seg_sa, n, self.in_features);
        let l = self.seg_sa.len();
        let fp: f64 = self.seg_fp.iter().zip(self.fp_in_channels()).enumerate().map(|(i, (w, cin))| mlp(sizes[l - 1 - i].0, cin, w)).sum();
        let fp_out = self.seg_fp.last().and_then(|w| w.last()).copied().unwrap_or(0);
        let head = mlp(n, fp_out, &[self.seg_channels, 2]);
        let [c1, c2, c3] = self.tnet_convs;
        let [f1, f2] = self.tnet_fcs;
        let tnet = mlp(s, 3, &[c1, c2, c3]) + mlp(1, c3 + self.num_classes, &[f1, f2, 3]);
        let (boxes, _) = backbone(&self.box_sa, s, self.in_features);
        let box_out = self.box_sa.last().map(SaLevel::out_channels).unwrap_or(0);
        let mut fcs = self.box_fc.clone();
        fcs.push(self.output_channels());
        seg + fp + head + tnet + boxes + mlp(1, box_out + self.num_classes, &fcs)
    }

    /// Width of the box net's output: centre residual (3), size residuals (3 per cluster), size
    /// logits, heading residuals, heading logits.
    pub fn output_channels(&self) -> usize {
        3 + 4 * self.anchors.len() + 2 * self.headings.len()
    }

    /// Input widths of the FP modules' first convs: the interpolated (coarser) features, then the
    /// target level's (none for the input level; the one-hot rides on the coarsest).
    pub fn fp_in_channels(&self) -> Vec<usize> {
        let l = self.seg_sa.len();
        // features per list index: 0 is the input level (dropped by the head), k the SA level k-1
        let feats: Vec<usize> = std::iter::once(0).chain(self.seg_sa.iter().map(SaLevel::out_channels)).collect();
        let mut source = feats[l] + self.num_classes;
        let mut out = Vec::with_capacity(self.seg_fp.len());
        for (i, fp) in self.seg_fp.iter().enumerate() {
            out.push(source + feats[l - 1 - i]);
            source = fp.last().copied().unwrap_or(0);
        }
        out
    }

    pub fn validate(&self) -> Result<(), crate::Error> {
        let bad = |m: String| Err(crate::Error::Config(m));
        if self.num_classes == 0 || self.anchors.len() != self.num_classes {
            return bad(format!("need one size cluster per class: {} clusters, {} classes", self.anchors.len(), self.num_classes));
        }
        if self.headings.is_empty() {
            return bad("headings is empty".into());
        }
        if !(1..=4096).contains(&self.max_points) || self.min_seg_points == 0 || self.min_seg_points > self.max_points {
            return bad(format!(
                "need 1 <= min_seg_points ({}) <= max_points ({}) <= 4096",
                self.min_seg_points, self.max_points
            ));
        }
        for (name, levels) in [("seg_sa", &self.seg_sa), ("box_sa", &self.box_sa)] {
            if levels.is_empty() {
                return bad(format!("{name} has no levels"));
            }
            for (i, lv) in levels.iter().enumerate() {
                let last = i + 1 == levels.len();
                if lv.npoint.is_none() != last {
                    return bad(format!("{name}: only the last level groups all points (level {i})"));
                }
                if lv.scales.is_empty() || lv.scales.iter().any(|s| s.mlp.is_empty() || s.mlp.contains(&0)) {
                    return bad(format!("{name} level {i}: every scale needs a non-empty MLP of non-zero widths"));
                }
                if last && lv.scales.len() != 1 {
                    return bad(format!("{name}: the group-all level has one MLP"));
                }
                // npoint may exceed the points a level receives (the release's box net asks 32
                // of as few as 16): mmcv's FPS then repeats index 0, and so do our twins.
                if let Some(np) = lv.npoint {
                    if !(1..=4096).contains(&np) {
                        return bad(format!("{name} level {i}: npoint {np} must be in 1..=4096"));
                    }
                    for s in &lv.scales {
                        if !(s.radius.is_finite() && s.radius > 0.0) || s.nsample == 0 || s.nsample > 1024 {
                            return bad(format!("{name} level {i}: radius must be > 0 and nsample in 1..=1024"));
                        }
                    }
                }
            }
        }
        if self.seg_fp.len() != self.seg_sa.len() || self.seg_fp.iter().any(|f| f.is_empty() || f.contains(&0)) {
            return bad(format!("seg_fp needs one non-empty MLP per seg_sa level ({} for {})", self.seg_fp.len(), self.seg_sa.len()));
        }
        if self.seg_channels == 0 || self.tnet_convs.contains(&0) || self.tnet_fcs.contains(&0) || self.box_fc.contains(&0) {
            return bad("layer widths must be non-zero".into());
        }
        if !(0.0..1.0).contains(&self.seg_dropout) || !(self.norm_eps > 0.0) || !(0.0..=1.0).contains(&self.norm_momentum) {
            return bad("seg_dropout must be in [0, 1), norm_eps > 0, norm_momentum in [0, 1]".into());
        }
        if self.anchors.iter().flatten().chain(&self.headings).any(|v| !v.is_finite()) || self.anchors.iter().flatten().any(|&v| v <= 0.0) {
            return bad("anchors must be positive and headings finite".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_widths_match_the_checkpoint() {
        let c = FrustumPointNetConfig::release();
        c.validate().unwrap();
        // seg_decode_head.FP_modules.{0,1,2}.mlps.layer0.conv.weight: [128, 1667|448|128, 1, 1]
        assert_eq!(c.fp_in_channels(), vec![1667, 448, 128]);
        assert_eq!(c.output_channels(), 39);
        assert_eq!(c.seg_sa[1].out_channels(), 640);
        FrustumPointNetConfig::tiny().validate().unwrap();
    }

    #[test]
    fn bad_configs_are_errors() {
        let mut c = FrustumPointNetConfig::release();
        c.seg_sa[0].npoint = Some(5000);
        assert!(c.validate().unwrap_err().to_string().contains("npoint 5000"));
        let mut c = FrustumPointNetConfig::release();
        c.anchors.pop();
        assert!(c.validate().is_err());
        let mut c = FrustumPointNetConfig::release();
        c.seg_fp.pop();
        assert!(c.validate().is_err());
    }
}

#[cfg(test)]
mod flops_tests {
    use super::FrustumPointNetConfig;

    /// The release's products written out layer by layer (rows x in -> out, 2 FLOPs a product):
    /// the count the training benchmark's "time / arithmetic" rests on.
    #[test]
    fn the_release_forward_flops_are_its_layers_products() {
        let mlp = |rows: usize, cin: usize, widths: &[usize]| -> usize {
            let mut c = cin;
            widths.iter().map(|&w| std::mem::replace(&mut c, w) * w * rows * 2).sum()
        };
        let (n, s) = (128, 117);
        let seg = mlp(128 * 32, 5, &[32, 32, 64]) + mlp(128 * 64, 5, &[64, 64, 128]) + mlp(128 * 128, 5, &[64, 96, 128])
            + mlp(32 * 64, 323, &[64, 64, 128]) + mlp(32 * 64, 323, &[128, 128, 256]) + mlp(32 * 128, 323, &[128, 128, 256])
            + mlp(32, 643, &[128, 256, 1024]);
        let fp = mlp(32, 1024 + 3 + 640, &[128, 128]) + mlp(128, 128 + 320, &[128, 128]) + mlp(n, 128, &[128, 128]);
        let head = mlp(n, 128, &[128, 2]);
        let tnet = mlp(s, 3, &[64, 128, 256]) + mlp(1, 256 + 3, &[256, 128, 3]);
        let boxes = mlp(32 * 32, 5, &[64, 64, 128]) + mlp(16 * 16, 131, &[128, 128, 256]) + mlp(16, 259, &[256, 256, 512]);
        let fcs = mlp(1, 512 + 3, &[512, 256, 39]);
        let want = (seg + fp + head + tnet + boxes + fcs) as f64;
        assert_eq!(FrustumPointNetConfig::release().forward_flops(n, s), want);
    }
}
