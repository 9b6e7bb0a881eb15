//! The full-size Faster R-CNN (the release's R101-FPN config) on a real KITTI image (image_2 of
//! 000107 in data/sample, 1242x375 -> 1333x402, padded 1344x416): the shared CPU engine (the
//! CPU's default), Burn on flex and Burn on wgpu. Per engine, medians of a few runs: the
//! network (backbone, FPN, RPN convs, RoIAlign and the RoI head's FCs, with the read-backs) and
//! the post-processing (RPN top-k, decode, NMS; RCNN decode, soft-NMS) apart, as
//! tools/mmdet_reference/bench_vs_mmdet.sh times mmdet. Also: the convs' GFLOP/s against the
//! `gemm` roofline measured here on a conv-shaped product, and the peak resident memory after
//! the CPU engine (it runs first).
//!
//! Weights: `HLCF_FRCNN_WEIGHTS=<file.safetensors>` (mmdet names), else random ones (the
//! network's time does not depend on the values). `HLCF_FRCNN_BENCH_RUNS` (default 3) timed
//! runs after one warm-up; `HLCF_FRCNN_BENCH_ENGINES` (default `host,host-direct,flex,wgpu`;
//! `host-direct` is the CPU engine with its stride-1 3x3 convs direct instead of Winograd's, and
//! prints the ratio to `host` measured in the same run).
//!
//!     CARGO_TARGET_DIR=/var/cache/hlcf/target cargo bench --workspace --bench faster_rcnn

#[path = "common/roofline.rs"]
mod roofline;

use burn::tensor::Device;
use roofline::gemm_roofline;
use models::faster_rcnn::preprocess::{self, ImageU8};
use models::faster_rcnn::{FasterRcnn, FasterRcnnConfig};
use models::cpu_engine::ConvAlgorithm;
use models::Engine;
use std::path::PathBuf;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Multiply-adds of the convs before the RoI head (ResNet, FPN, RPN) on a padded input.
fn conv_macs(cfg: &FasterRcnnConfig, (ph, pw): (usize, usize)) -> f64 {
    let conv = |h: usize, w: usize, k: usize, cin: usize, cout: usize| (h * w * k * k * cin * cout) as f64;
    let (mut h, mut w) = (ph / 2, pw / 2);
    let b = cfg.base_channels;
    let mut macs = conv(h, w, 7, 3, b);
    (h, w) = (h / 2, w / 2);
    let mut cin = b;
    let mut sizes = Vec::new();
    for (i, &n) in cfg.stage_blocks().unwrap().iter().enumerate() {
        let planes = b << i;
        for blk in 0..n {
            let stride = if i > 0 && blk == 0 { 2 } else { 1 };
            let (ho, wo) = (h / stride, w / stride);
            macs += conv(h, w, 1, cin, planes) + conv(ho, wo, 3, planes, planes) + conv(ho, wo, 1, planes, planes * 4);
            if blk == 0 {
                macs += conv(ho, wo, 1, cin, planes * 4);
            }
            (h, w, cin) = (ho, wo, planes * 4);
        }
        sizes.push((h, w, cin));
    }
    let f = cfg.fpn_channels;
    for &(h, w, c) in &sizes {
        macs += conv(h, w, 1, c, f) + conv(h, w, 3, f, f);
    }
    let a = cfg.num_anchors();
    let mut levels: Vec<(usize, usize)> = sizes.iter().map(|s| (s.0, s.1)).collect();
    levels.push((sizes[3].0.div_ceil(2), sizes[3].1.div_ceil(2)));
    for (h, w) in levels {
        macs += conv(h, w, 3, f, f) + conv(h, w, 1, f, a * 5);
    }
    macs
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

fn bench(name: &str, device: &Device, engine: Engine, algo: ConvAlgorithm, img: &ImageU8, runs: usize, macs: f64) -> Option<f64> {
    let cfg = FasterRcnnConfig::release();
    let m = match std::env::var_os("HLCF_FRCNN_WEIGHTS") {
        Some(p) => FasterRcnn::load(cfg, PathBuf::from(p).as_path(), device).expect("load weights"),
        None => FasterRcnn::new_random(cfg, device).expect("model"),
    };
    let m = m.with_engine(engine).expect("engine");
    // (the CPU engine is built with ConvAlgorithm::Auto)
    let m = if algo != ConvAlgorithm::Auto { m.with_conv_algorithm(algo).expect("conv algorithm") } else { m };
    let t0 = Instant::now();
    let first = m.detect(img).expect("detect");
    let cold = ms(t0);
    let (mut pre, mut net, mut conv, mut post, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..runs {
        let t = Instant::now();
        let (_, input) = preprocess::prepare(img, m.config.resize_scale);
        pre.push(ms(t));
        let t1 = Instant::now();
        let (_, neck, rpn) = m.stage_one(&input, false).expect("stage one");
        let t_conv = ms(t1);
        let t2 = Instant::now();
        let (props, _) = m.proposals(&rpn, input.img_hw).expect("proposals");
        let t_rpn_post = ms(t2);
        let t3 = Instant::now();
        let (_, cls, reg) = m.roi_stage(&neck, &props, false).expect("roi stage");
        let t_roi = ms(t3);
        let t4 = Instant::now();
        let dets = m.detections(&props, &cls, &reg, &input).expect("detections");
        let t_rcnn_post = ms(t4);
        total.push(ms(t));
        assert_eq!(dets.len(), first.len());
        conv.push(t_conv);
        net.push(t_conv + t_roi);
        post.push(t_rpn_post + t_rcnn_post);
    }
    let (net, post, conv) = (median(net), median(post), median(conv));
    println!(
        "{name:11}: {:9.1} ms/image median of {runs} (network {net:.1}, post-processing {post:.1}, resize+normalise {:.1}); \
         convs {conv:.1} ms = {:.0} GFLOP/s; first run {cold:.0} ms; {} detections",
        net + post,
        median(pre),
        2.0 * macs / conv / 1e6,
        first.len()
    );
    let _ = median(total);
    Some(net + post)
}

fn main() {
    let runs: usize = std::env::var("HLCF_FRCNN_BENCH_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
    let path = testdata::sample_root().join("training/image_2/000107.png");
    let img = image::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    let img = ImageU8 { width: img.width() as usize, height: img.height() as usize, channels: 3, data: img.into_raw() };
    let cfg = FasterRcnnConfig::release();
    let (_, input) = preprocess::prepare(&img, cfg.resize_scale);
    let macs = conv_macs(&cfg, input.padded_hw);
    println!(
        "Faster R-CNN R101-FPN (release config) on {} ({}x{} -> padded {}x{}), weights {}; convs {:.1} GFLOP",
        path.display(),
        img.width,
        img.height,
        input.padded_hw.1,
        input.padded_hw.0,
        std::env::var("HLCF_FRCNN_WEIGHTS").unwrap_or_else(|_| "random".into()),
        2.0 * macs / 1e9
    );
    println!("gemm roofline (conv-shaped product, {} threads): {:.0} GFLOP/s", rayon::current_num_threads(), gemm_roofline());
    let engines = std::env::var("HLCF_FRCNN_BENCH_ENGINES").unwrap_or_else(|_| "host,host-direct,flex,wgpu".into());
    let mut host = None;
    for e in engines.split(',') {
        match e.trim() {
            "host" => {
                let t = bench("host", &Device::flex(), Engine::Host, ConvAlgorithm::Auto, &img, runs, macs);
                if let Some(mb) = peak_rss_mb() {
                    println!("peak resident memory after the CPU engine: {mb:.0} MB");
                }
                host = t;
            }
            "host-direct" => {
                let t = bench("host-direct", &Device::flex(), Engine::Host, ConvAlgorithm::Direct, &img, runs, macs);
                if let (Some(h), Some(d)) = (host, t) {
                    println!("Winograd's 3x3 convs (host) against the direct ones (host-direct): {:.2}x on the image", d / h);
                }
            }
            "flex" => {
                bench("flex", &Device::flex(), Engine::Burn, ConvAlgorithm::Auto, &img, runs, macs);
            }
            "wgpu" => match gpu::GpuContext::new().map_err(|e| e.to_string()).and_then(|c| models::burn_device_on(&c).map_err(|e| e.to_string())) {
                Ok(dev) => {
                    bench("wgpu", &dev, Engine::Burn, ConvAlgorithm::Auto, &img, runs, macs);
                }
                Err(err) => println!("wgpu : SKIPPED (no device: {err})"),
            },
            other => println!("unknown engine {other:?} (host, host-direct, flex, wgpu)"),
        }
    }
}
