//! Host slices of flex tensors and back, for the CPU backend's extension ops
//! ([`crate::batch_norm_relu`], [`crate::pointwise`]).

use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::NodeId;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Flex, TensorMetadata};
use burn::tensor::TensorData;

/// The values of a flex tensor, borrowed when it is contiguous.
pub(crate) fn values(t: &FloatTensor<Flex>) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("flex extension ops take f32 tensors").to_vec()),
    }
}

/// An extension op's backward hands each gradient it computed to its parent, for the parents
/// the graph tracks (`parents`: the op's `ops.parents`, by id).
pub(crate) fn register_parents<B: Backend, const N: usize>(grads: &mut Gradients, parents: [Option<NodeId>; N], out: [Option<FloatTensor<B>>; N]) {
    for (id, g) in parents.into_iter().zip(out) {
        if let (Some(id), Some(g)) = (id, g) {
            grads.register::<B>(id, g);
        }
    }
}

/// `(rows, channels)` of a map that is pooled over groups of `group` rows; `what` names the op
/// in the panic of a caller's shape bug.
pub(crate) fn grouped_dims(t: &FloatTensor<Flex>, group: usize, what: &str) -> (usize, usize) {
    let (rows, c) = dims2(t, what);
    assert!(group > 0 && rows % group == 0, "{what}: {rows} rows in groups of {group}");
    (rows, c)
}

/// `(rows, columns)` of a 2-D tensor; `what` names it in the panic of a caller's shape bug.
pub(crate) fn dims2(t: &FloatTensor<Flex>, what: &str) -> (usize, usize) {
    let shape = t.shape();
    assert_eq!(shape.num_dims(), 2, "{what} must be 2-D");
    (shape[0], shape[1])
}

/// A flex tensor owning `values` (no copy).
pub(crate) fn flex_tensor(values: Vec<f32>, shape: [usize; 2]) -> FloatTensor<Flex> {
    FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
}

/// A 1-D flex tensor owning `values`.
pub(crate) fn flex_vector(values: Vec<f32>) -> FloatTensor<Flex> {
    let n = values.len();
    FloatTensor::<Flex>::from_data(TensorData::new(values, [n]))
}

/// max |a - b| / max |b|: how far an extension op's result is from its reference (tests).
#[cfg(test)]
pub(crate) fn max_rel(a: burn::tensor::Tensor<2>, b: burn::tensor::Tensor<2>) -> f32 {
    let scale: f32 = b.clone().abs().max().into_scalar();
    let diff: f32 = (a - b).abs().max().into_scalar();
    diff / scale.max(1e-30)
}
