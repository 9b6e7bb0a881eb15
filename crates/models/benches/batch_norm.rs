//! Train-mode BatchNorm + ReLU on the CPU backend with autodiff (forward and backward), at the
//! localizer's largest map (batch 32 x 128 centres x 128 samples = 524,288 rows x 128 channels):
//! the implementations side by side in one run, as ratios against the first (the composition
//! of tensor ops). `HLCF_BN_ROWS` sets the rows; `HLCF_BN_ONLY` runs only the variants whose
//! name contains it.
use burn::module::Module;
use burn::nn::BatchNormConfig;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Distribution, Tensor};
use std::time::Instant;

type Variant<'a> = (&'static str, Box<dyn Fn(Tensor<2>) -> Tensor<2> + 'a>);

fn main() {
    let rows: usize = std::env::var("HLCF_BN_ROWS").ok().and_then(|v| v.parse().ok()).unwrap_or(524_288);
    let only = std::env::var("HLCF_BN_ONLY").unwrap_or_default();
    let c = 128;
    let runs = 5;
    let dev = Device::flex().autodiff();
    let bn = BatchNormConfig::new(c).init(&Device::flex()).fork(&dev).train();
    let variants: Vec<Variant> = vec![
        ("composite (batch_norm_rows + relu)", Box::new(|x| relu(models::frustum_pointnet::network::batch_norm_rows(&bn, x)))),
        ("fused (batch_norm_relu)", Box::new(|x| models::frustum_pointnet::network::batch_norm_relu_rows(&bn, x))),
        (
            "burn's batch_norm_train + relu",
            Box::new(|x| relu(burn::tensor::module::batch_norm_train(x, bn.gamma.val(), bn.beta.val(), 1e-5).output)),
        ),
        ("no normalisation (y = x): the loss's own cost", Box::new(|x| x)),
    ];
    let cpu = Device::flex();
    let x_data = Tensor::<2>::random([rows, c], Distribution::Normal(0.5, 2.0), &cpu).into_data();
    let g_data = Tensor::<2>::random([rows, c], Distribution::Normal(0.0, 1.0), &cpu).into_data();
    println!("train-mode BatchNorm + ReLU, {rows} x {c}, forward + backward, best of {runs}:");
    for round in 0..2 {
        let mut base = None;
        for (name, f) in variants.iter().filter(|(n, _)| n.contains(&only)) {
            let mut best = f64::MAX;
            for _ in 0..runs {
                let x = Tensor::<2>::from_data(x_data.clone(), &dev).require_grad();
                let g = Tensor::<2>::from_data(g_data.clone(), &dev);
                let t = Instant::now();
                let y = f(x.clone());
                let grads = (y * g).sum().backward();
                let dx = x.grad(&grads).expect("input gradient");
                let _ = dx.sum().into_scalar::<f32>();
                best = best.min(t.elapsed().as_secs_f64() * 1e3);
            }
            let b = *base.get_or_insert(best);
            if round == 1 {
                println!("  {name:46}: {best:8.1} ms, ratio to the first {:.2}", best / b);
            }
        }
    }
}
