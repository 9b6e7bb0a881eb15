//! A 1x1 convolution over the rows of `[rows, in]`, `x W^T + b`, as ONE operation on Burn's CPU
//! backend, forward and backward: the localizer's PointNet++ MLPs, T-Net convs and segmentation
//! head, whose maps reach 0.5M rows at batch 32.
//!
//! Why: composed of Burn ops the product, its bias and their backward are five autodiff nodes,
//! and flex allocates every product's output by zero-filling a buffer and then copying it into
//! an aligned one (two extra passes over maps of up to 256 MB, on one thread). Here the forward
//! writes the bias rows and accumulates the product onto them in place; the backward is the two
//! products of the gradient (`dx = g W`, `dW = g^T x`, into zero-filled buffers) and the bias
//! gradient's column sums (f64), each only where its parent needs it (a layer without a bias
//! passes a constant zero one). Products go through [`crate::cpu_engine::matmul`] (the `gemm`
//! crate, all threads), the weight gradient through [`crate::cpu_engine::transposed_product`]
//! (row blocks, one thread each).
//!
//! The op is a Burn backend extension on flex and on autodiff-over-flex, like
//! [`crate::batch_norm_relu`]; other devices keep the composition in
//! [`crate::frustum_pointnet::network`].

use crate::cpu_engine::{matmul, transposed_product, View};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use crate::flex_host::{dims2, flex_tensor, flex_vector, register_parents, values};
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::Tensor;
use gemm::Parallelism;
use rayon::prelude::*;

/// Rows per task of the bias gradient's sums.
const ROWS_PER_TASK: usize = 1024;

#[backend_extension(Flex, Autodiff)]
pub trait PointwiseBackend: Backend {
    /// `x W^T + b`: `x` `[rows, in]`, `w` `[out, in]`, `b` `[out]`; `[rows, out]`.
    fn pointwise_linear(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Which of [`PointwiseBackend::pointwise_linear`]'s inputs need a gradient.
#[derive(Debug, Clone, Copy)]
pub struct Wanted {
    pub x: bool,
    pub w: bool,
    pub b: bool,
}

/// The gradients of `x`, `w` and `b`, each where wanted.
pub type Grads<T> = (Option<T>, Option<T>, Option<T>);

/// The backward of [`PointwiseBackend::pointwise_linear`] on the inner backend.
pub trait PointwiseBackward: Backend {
    fn pointwise_linear_backward(x: FloatTensor<Self>, w: FloatTensor<Self>, g: FloatTensor<Self>, wanted: Wanted) -> Grads<FloatTensor<Self>>;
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

/// The gradients on host slices, each where wanted: `dx = g W` (`[rows, in]`), `dW = g^T x`
/// (`[out, in]`), `db` the column sums of `g`.
pub fn backward_host(x: &[f32], w: &[f32], g: &[f32], (rows, cin, cout): (usize, usize, usize), wanted: Wanted) -> Grads<Vec<f32>> {
    let dx = wanted.x.then(|| {
        let mut dx = vec![0f32; rows * cin];
        matmul((rows, cin, cout), &mut dx, View::rows(0, cin), false, g, View::rows(0, cout), w, View::rows(0, cin), Parallelism::Rayon(0));
        dx
    });
    let dw = wanted.w.then(|| transposed_product(g, x, rows, cout, cin));
    let db = wanted.b.then(|| column_sums(g, cout));
    (dx, dw, db)
}

/// The column sums of `[rows, c]` in f64, in parallel tasks of rows.
fn column_sums(g: &[f32], c: usize) -> Vec<f32> {
    let sums: Vec<Vec<f64>> = g
        .par_chunks((ROWS_PER_TASK * c).max(1))
        .map(|part| {
            let mut s = vec![0f64; c];
            crate::simd::k_column_sums(part, &mut s);
            s
        })
        .collect();
    let mut total = vec![0f64; c];
    for s in sums {
        total.iter_mut().zip(&s).for_each(|(a, v)| *a += v);
    }
    total.into_iter().map(|v| v as f32).collect()
}

impl PointwiseBackend for Flex {
    fn pointwise_linear(x: FloatTensor<Self>, w: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        let (rows, cin) = dims2(&x, "pointwise's x");
        let (cout, win) = dims2(&w, "pointwise's w");
        assert_eq!(cin, win, "pointwise: x has {cin} channels, w takes {win}");
        assert_eq!(b.shape().num_elements(), cout, "pointwise: bias size");
        flex_tensor(forward_host(&values(&x), &values(&w), &values(&b), rows, cin, cout), [rows, cout])
    }
}

impl PointwiseBackward for Flex {
    fn pointwise_linear_backward(x: FloatTensor<Self>, w: FloatTensor<Self>, g: FloatTensor<Self>, wanted: Wanted) -> Grads<FloatTensor<Self>> {
        let (rows, cin) = dims2(&x, "pointwise's x");
        let (cout, _) = dims2(&w, "pointwise's w");
        let (dx, dw, db) = backward_host(&values(&x), &values(&w), &values(&g), (rows, cin, cout), wanted);
        (dx.map(|v| flex_tensor(v, [rows, cin])), dw.map(|v| flex_tensor(v, [cout, cin])), db.map(flex_vector))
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
        let wanted = Wanted { x: node_x.is_some(), w: node_w.is_some(), b: node_b.is_some() };
        let (dx, dw, db) = B::pointwise_linear_backward(x, w, grad, wanted);
        register_parents::<B, 3>(grads, [node_x, node_w, node_b].map(|p| p.map(|n| n.id)), [dx, dw, db]);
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
    use crate::flex_host::max_rel;
    use burn::tensor::{Device, Tensor, TensorData};


    /// The one operation against Burn's composition (matmul, transpose, bias), through autodiff on
    /// flex: the output and the gradients of x, W and b; with x a constant, and with b a constant
    /// (a layer without a bias), no gradient for them.
    #[test]
    fn pointwise_equals_the_composition_forward_and_backward() {
        let dev = Device::flex().autodiff();
        let (rows, cin, cout) = (9000, 7, 5);
        let t2 = |v: Vec<f32>, s: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, s), &dev);
        for (x_tracked, b_tracked) in [(true, true), (false, true), (true, false)] {
            let x = t2(testdata::uniform(rows * cin, 1), [rows, cin]);
            let x = if x_tracked { x.require_grad() } else { x };
            let w = t2(testdata::uniform(cout * cin, 2), [cout, cin]).require_grad();
            let b = Tensor::<1>::from_data(TensorData::new(testdata::uniform(cout, 3), [cout]), &dev);
            let b = if b_tracked { b.require_grad() } else { b };
            let g = t2(testdata::uniform(rows * cout, 4), [rows, cout]);
            let ours = pointwise_linear(x.clone(), w.clone(), b.clone());
            let theirs = x.clone().matmul(w.clone().transpose()) + b.clone().unsqueeze_dim::<2>(0);
            assert!(max_rel(ours.clone().inner(), theirs.clone().inner()) <= 1e-6, "output");
            let ga = (ours * g.clone()).sum().backward();
            let gb = (theirs * g).sum().backward();
            let row = |t: Tensor<1>| t.unsqueeze_dim::<2>(0);
            assert!(max_rel(w.grad(&ga).unwrap(), w.grad(&gb).unwrap()) <= 1e-5, "weight gradient");
            match b_tracked {
                true => assert!(max_rel(row(b.grad(&ga).unwrap()), row(b.grad(&gb).unwrap())) <= 1e-5, "bias gradient"),
                false => assert!(b.grad(&ga).is_none(), "a constant bias got a gradient"),
            }
            match x_tracked {
                true => assert!(max_rel(x.grad(&ga).unwrap(), x.grad(&gb).unwrap()) <= 1e-6, "input gradient"),
                false => assert!(x.grad(&ga).is_none(), "a constant input got a gradient"),
            }
        }
    }
}
