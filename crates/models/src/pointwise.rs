//! A 1x1 convolution over the rows of `[rows, in]`, `x W^T + b`, as ONE operation on Burn's CPU
//! backend, forward and backward: the localizer's PointNet++ MLPs, T-Net convs and segmentation
//! head, whose maps reach 0.5M rows at batch 32.
//!
//! Why: composed of Burn ops the product, its bias and their backward are five autodiff nodes,
//! and flex allocates every product's output by zero-filling a buffer and then copying it into
//! an aligned one (two extra passes over maps of up to 256 MB, on one thread). Here the forward
//! writes the bias rows and accumulates the product onto them in place; the backward is the two
//! products of the gradient (`dx = g W`, `dW = g^T x`, each only where its parent needs it, into
//! zero-filled buffers) and the bias gradient's column sums (f64). Products go through [`crate::cpu_engine::matmul`]
//! (the `gemm` crate, all threads).
//!
//! The op is a Burn backend extension on flex and on autodiff-over-flex, like
//! [`crate::batch_norm_relu`]; other devices keep the composition in
//! [`crate::frustum_pointnet::network`].

use crate::cpu_engine::{matmul, View};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::{Tensor, TensorData};
use gemm::Parallelism;
use rayon::prelude::*;

/// Rows per task of the bias gradient's sums.
const ROWS_PER_TASK: usize = 4096;

#[backend_extension(Flex, Autodiff)]
pub trait PointwiseBackend: Backend {
    /// `x W^T + b`: `x` `[rows, in]`, `w` `[out, in]`, `b` `[out]`; `[rows, out]`.
    fn pointwise_linear(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// The backward of [`PointwiseBackend::pointwise_linear`] on the inner backend: the gradients
/// of `x` and `w` where asked for, and of `b`.
pub trait PointwiseBackward: Backend {
    #[allow(clippy::type_complexity)]
    fn pointwise_linear_backward(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        g: FloatTensor<Self>,
        want_x: bool,
        want_w: bool,
    ) -> (Option<FloatTensor<Self>>, Option<FloatTensor<Self>>, FloatTensor<Self>);
}

/// The values of a flex tensor, borrowed when it is contiguous.
fn values(t: &FloatTensor<Flex>) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("pointwise: f32 tensors").to_vec()),
    }
}

fn dims2(t: &FloatTensor<Flex>, what: &str) -> (usize, usize) {
    let s = t.shape();
    assert_eq!(s.num_dims(), 2, "pointwise: {what} must be 2-D");
    (s[0], s[1])
}

fn flex_tensor(values: Vec<f32>, shape: [usize; 2]) -> FloatTensor<Flex> {
    FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
}

/// `x W^T + b` on host slices.
pub fn forward_host(x: &[f32], w: &[f32], b: &[f32], rows: usize, cin: usize, cout: usize) -> Vec<f32> {
    let mut y: Vec<f32> = Vec::with_capacity(rows * cout);
    for _ in 0..rows {
        y.extend_from_slice(b);
    }
    // W^T (in x out): element (i, o) at o * in + i
    matmul((rows, cout, cin), &mut y, View::rows(0, cout), true, x, View::rows(0, cin), w, View { off: 0, rs: 1, cs: cin }, Parallelism::Rayon(0));
    y
}

/// The gradients on host slices: `dx = g W` (`[rows, in]`) and `dW = g^T x` (`[out, in]`) where
/// wanted, `db` the column sums of `g`.
#[allow(clippy::type_complexity)]
pub fn backward_host(
    x: &[f32],
    w: &[f32],
    g: &[f32],
    (rows, cin, cout): (usize, usize, usize),
    want_x: bool,
    want_w: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>, Vec<f32>) {
    let dx = want_x.then(|| {
        let mut dx = vec![0f32; rows * cin];
        matmul((rows, cin, cout), &mut dx, View::rows(0, cin), false, g, View::rows(0, cout), w, View::rows(0, cin), Parallelism::Rayon(0));
        dx
    });
    let dw = want_w.then(|| {
        let mut dw = vec![0f32; cout * cin];
        // g^T (out x rows): element (o, r) at r * out + o
        matmul((cout, cin, rows), &mut dw, View::rows(0, cin), false, g, View { off: 0, rs: 1, cs: cout }, x, View::rows(0, cin), Parallelism::Rayon(0));
        dw
    });
    let chunk = ROWS_PER_TASK * cout;
    let sums: Vec<Vec<f64>> = g
        .par_chunks(chunk.max(1))
        .map(|part| {
            let mut s = vec![0f64; cout];
            for row in part.chunks_exact(cout) {
                s.iter_mut().zip(row).for_each(|(a, &v)| *a += v as f64);
            }
            s
        })
        .collect();
    let mut db = vec![0f64; cout];
    for s in sums {
        db.iter_mut().zip(&s).for_each(|(a, v)| *a += v);
    }
    (dx, dw, db.into_iter().map(|v| v as f32).collect())
}

impl PointwiseBackend for Flex {
    fn pointwise_linear(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        let (rows, cin) = dims2(&x, "x");
        let (cout, win) = dims2(&w, "w");
        assert_eq!(cin, win, "pointwise: x has {cin} channels, w takes {win}");
        assert_eq!(b.shape().num_elements(), cout, "pointwise: bias size");
        flex_tensor(forward_host(&values(&x), &values(&w), &values(&b), rows, cin, cout), [rows, cout])
    }
}

impl PointwiseBackward for Flex {
    fn pointwise_linear_backward(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        g: FloatTensor<Self>,
        want_x: bool,
        want_w: bool,
    ) -> (Option<FloatTensor<Self>>, Option<FloatTensor<Self>>, FloatTensor<Self>) {
        let (rows, cin) = dims2(&x, "x");
        let (cout, _) = dims2(&w, "w");
        let (dx, dw, db) = backward_host(&values(&x), &values(&w), &values(&g), (rows, cin, cout), want_x, want_w);
        let n = db.len();
        (
            dx.map(|v| flex_tensor(v, [rows, cin])),
            dw.map(|v| flex_tensor(v, [cout, cin])),
            FloatTensor::<Flex>::from_data(TensorData::new(db, [n])),
        )
    }
}

#[derive(Debug)]
struct PointwiseOp;

impl<B: PointwiseBackend + PointwiseBackward> Backward<B, 3> for PointwiseOp {
    /// The forward's input and weight.
    type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_w, node_b] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, w) = ops.state;
        let (dx, dw, db) = B::pointwise_linear_backward(x, w, grad, node_x.is_some(), node_w.is_some());
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<B>(node.id, dx);
        }
        if let (Some(node), Some(dw)) = (node_w, dw) {
            grads.register::<B>(node.id, dw);
        }
        if let Some(node) = node_b {
            grads.register::<B>(node.id, db);
        }
    }
}

impl<B: PointwiseBackend + PointwiseBackward, C: CheckpointStrategy> PointwiseBackend for Autodiff<B, C> {
    fn pointwise_linear(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        let (xp, xn) = x.into_parts();
        let (wp, wn) = w.into_parts();
        let (bp, bn) = b.into_parts();
        let y = B::pointwise_linear(xp.clone(), wp.clone(), bp);
        match PointwiseOp.prepare::<C>([xn, wn, bn]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((xp, wp), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

/// `x W^T + b` over the rows of `x` `[rows, in]` (`w` `[out, in]`, `b` `[out]`). Only where
/// [`crate::batch_norm_relu::supported`] (flex, with or without autodiff).
pub fn pointwise_linear(x: Tensor<2>, w: Tensor<2>, b: Tensor<1>) -> Tensor<2> {
    Tensor::from_dispatch(Dispatch::pointwise_linear(x.into_dispatch(), w.into_dispatch(), b.into_dispatch()))
}

#[cfg(test)]
mod tests {
    use super::pointwise_linear;
    use burn::tensor::{Device, Tensor, TensorData};

    fn seeded(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) as f32
            })
            .collect()
    }

    fn max_rel(a: Tensor<2>, b: Tensor<2>) -> f32 {
        let scale: f32 = b.clone().abs().max().into_scalar();
        let diff: f32 = (a - b).abs().max().into_scalar();
        diff / scale.max(1e-30)
    }

    /// The one operation against Burn's composition (matmul, transpose, bias), through autodiff on
    /// flex: the output and the gradients of x, W and b; and with x a constant (no gradient asked).
    #[test]
    fn pointwise_equals_the_composition_forward_and_backward() {
        let dev = Device::flex().autodiff();
        let (rows, cin, cout) = (9000, 7, 5);
        let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &dev);
        for x_tracked in [true, false] {
            let x = t2(seeded(rows * cin, 1), [rows, cin]);
            let x = if x_tracked { x.require_grad() } else { x };
            let w = t2(seeded(cout * cin, 2), [cout, cin]).require_grad();
            let b = Tensor::<1>::from_data(TensorData::new(seeded(cout, 3), [cout]), &dev).require_grad();
            let g = t2(seeded(rows * cout, 4), [rows, cout]);
            let ours = pointwise_linear(x.clone(), w.clone(), b.clone());
            let theirs = x.clone().matmul(w.clone().transpose()) + b.clone().unsqueeze_dim::<2>(0);
            assert!(max_rel(ours.clone().inner(), theirs.clone().inner()) <= 1e-6, "output");
            let ga = (ours * g.clone()).sum().backward();
            let gb = (theirs * g).sum().backward();
            let row = |t: Tensor<1>| t.unsqueeze_dim::<2>(0);
            assert!(max_rel(w.grad(&ga).unwrap(), w.grad(&gb).unwrap()) <= 1e-5, "weight gradient");
            assert!(max_rel(row(b.grad(&ga).unwrap()), row(b.grad(&gb).unwrap())) <= 1e-5, "bias gradient");
            match x_tracked {
                true => assert!(max_rel(x.grad(&ga).unwrap(), x.grad(&gb).unwrap()) <= 1e-6, "input gradient"),
                false => assert!(x.grad(&ga).is_none(), "a constant input got a gradient"),
            }
        }
    }
}
