//! The module paths mirror mmdet3d's state_dict: a safetensors file with exactly the stock
//! KITTI 3-class keys (tests/data, from the released checkpoint) loads, every value lands where
//! mmdet3d has it, and any missing, mis-shaped or extra key is an error that names it.

mod common;
use burn::tensor::Device;
use common::*;
use models::layers::Layer;
use models::{PointPillars, PointPillarsConfig};
use std::collections::BTreeMap;

/// Every stock key with distinct values: element i of key number k is k + i / 1e4.
fn stock_file() -> BTreeMap<String, St> {
    let mut m = BTreeMap::new();
    for (k, (name, shape)) in stock_keys().into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let t = if name.ends_with("num_batches_tracked") {
            St { dtype: "I64".into(), shape, bytes: 7i64.to_le_bytes().to_vec() }
        } else if name.ends_with("running_var") {
            St::f32(&shape, &(0..n).map(|i| 1.0 + k as f32 + i as f32 * 1e-4).collect::<Vec<_>>())
        } else {
            St::f32(&shape, &(0..n).map(|i| k as f32 + i as f32 * 1e-4).collect::<Vec<_>>())
        };
        m.insert(name, t);
    }
    m
}

fn vals<const D: usize>(t: burn::tensor::Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn stock_keys_load_into_the_mirrored_paths() {
    let file = stock_file();
    let dev = Device::flex();
    let m = PointPillars::load_bytes(PointPillarsConfig::kitti_3class(), safetensors_bytes(&file), &dev).expect("load");
    let want = |k: &str| file[k].to_f32();

    // Linear: PyTorch [out, in] -> Burn [in, out]
    let lin = vals(m.net().voxel_encoder.pfn_layers[0].linear.weight.val());
    let w = want("voxel_encoder.pfn_layers.0.linear.weight"); // [64, 10]
    for o in 0..64 {
        for i in 0..10 {
            assert_eq!(lin[i * 64 + o], w[o * 10 + i]);
        }
    }
    let norm = &m.net().voxel_encoder.pfn_layers[0].norm;
    assert_eq!(vals(norm.gamma.val()), want("voxel_encoder.pfn_layers.0.norm.weight"));
    assert_eq!(vals(norm.beta.val()), want("voxel_encoder.pfn_layers.0.norm.bias"));
    assert_eq!(vals(norm.running_mean.value()), want("voxel_encoder.pfn_layers.0.norm.running_mean"));
    assert_eq!(vals(norm.running_var.value()), want("voxel_encoder.pfn_layers.0.norm.running_var"));

    // Sequential indices, ReLUs included
    let Layer::Conv(c) = &m.net().backbone.blocks[1][12] else { panic!("blocks.1.12 is not a conv") };
    assert_eq!(vals(c.weight.val()), want("backbone.blocks.1.12.weight"));
    let Layer::Norm(b) = &m.net().backbone.blocks[2][16] else { panic!("blocks.2.16 is not a BN") };
    assert_eq!(vals(b.gamma.val()), want("backbone.blocks.2.16.weight"));
    assert_eq!(vals(b.running_var.value()), want("backbone.blocks.2.16.running_var"));
    let Layer::Deconv(d) = &m.net().neck.deblocks[2][0] else { panic!("deblocks.2.0 is not a deconv") };
    assert_eq!(vals(d.weight.val()), want("neck.deblocks.2.0.weight")); // [in, out, k, k] as PyTorch
    let Layer::Norm(b) = &m.net().neck.deblocks[0][1] else { panic!() };
    assert_eq!(vals(b.beta.val()), want("neck.deblocks.0.1.bias"));
    assert_eq!(vals(m.net().bbox_head.conv_dir_cls.bias.as_ref().unwrap().val()), want("bbox_head.conv_dir_cls.bias"));
    assert_eq!(vals(m.net().bbox_head.conv_cls.weight.val()), want("bbox_head.conv_cls.weight"));
}

fn load_err(file: &BTreeMap<String, St>) -> String {
    let dev = Device::flex();
    match PointPillars::load_bytes(PointPillarsConfig::kitti_3class(), safetensors_bytes(file), &dev) {
        Ok(_) => panic!("a bad file loaded"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_key_is_named() {
    let mut f = stock_file();
    f.remove("backbone.blocks.1.7.running_mean");
    f.remove("neck.deblocks.1.1.weight");
    let e = load_err(&f);
    assert!(e.contains("backbone.blocks.1.7.running_mean") && e.contains("neck.deblocks.1.1.weight"), "{e}");
}

#[test]
fn misshaped_key_is_named() {
    let mut f = stock_file();
    f.insert("bbox_head.conv_reg.bias".into(), St::f32(&[41], &[0.0; 41]));
    let e = load_err(&f);
    assert!(e.contains("bbox_head.conv_reg.bias") && e.contains("41"), "{e}");
}

#[test]
fn extra_key_is_named() {
    let mut f = stock_file();
    f.insert("backbone.blocks.3.0.weight".into(), St::f32(&[1], &[0.0]));
    let e = load_err(&f);
    assert!(e.contains("backbone.blocks.3.0.weight"), "{e}");
}

#[test]
fn empty_file_is_an_error() {
    let e = load_err(&BTreeMap::new());
    assert!(e.contains("missing"), "{e}");
}
