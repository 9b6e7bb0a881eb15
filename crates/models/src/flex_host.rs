//! Host slices of flex tensors and back, for the CPU backend's extension ops
//! ([`crate::batch_norm_relu`], [`crate::pointwise`]).

use burn::backend::tensor::FloatTensor;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::TensorData;

/// The values of a flex tensor, borrowed when it is contiguous.
pub(crate) fn values(t: &FloatTensor<Flex>) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("flex extension ops take f32 tensors").to_vec()),
    }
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
