//! Custom autodiff ops on burn's flex backend for the layers the networks spend their time
//! in: the dense layer ([`linear`]), multi-head attention ([`attention`]), [`layer_norm`],
//! the masked GRU's scan ([`gru_scan`]) and the activations ([`elu`], [`sigmoid`], [`tanh`]).
//!
//! burn composes each of these from several element-wise ops (ELU is five: relu, sub, exp,
//! sub, add), each a pass over memory, a fresh buffer and a node in the autodiff graph; its
//! `exp` is one libm call per element; and flex's matmul output (`FlexTensor::empty`) is a
//! zeroed `Vec<u8>` that `Bytes::from_bytes_vec` copies once more to raise its alignment.
//! Here each op is one forward pass (gemm called directly, the vectorised
//! [`crate::kernels`], work split across rayon's threads) and one hand-written backward from
//! what the forward saved, which brought the PS-Net step near PyTorch's (`gallop bench
//! learner`; the numbers are in docs/results/log.md).
//!
//! Every op keeps burn's parameters (`Linear`, `LayerNorm` modules: records and checkpoints do
//! not change), takes burn's own ops for a tensor on any other backend, and has a test that
//! holds its values and gradients to burn's.
use burn::backend::DispatchTensorKind;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::flex::{FlexTensor, Layout};
use burn::tensor::{Bytes, DType, Shape, Tensor};

mod act;
mod attention;
mod gru;
mod linear;
mod norm;

pub use act::{elu, sigmoid, tanh};
pub use attention::attention;
pub use gru::gru_scan;
pub use linear::linear;
pub use norm::{LAYER_NORM_EPS, layer_norm, layer_norm_layer};

/// A row-major f32 view of `t` (a copy only when `t` is strided).
pub(super) fn dense(t: FlexTensor) -> FlexTensor {
    assert_eq!(t.dtype(), DType::F32, "fused ops run on f32 tensors");
    if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() }
}

pub(super) fn f32s(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a dense tensor")
}

/// `dst [m, n] (+)= a [m, k] b [k, n]` with element strides `(row, col)` for `a` and `b`;
/// `dst` is row-major. `accumulate` adds to what `dst` holds.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_into(
    dst: &mut [f32],
    accumulate: bool,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    b_rs: usize,
    b_cs: usize,
) {
    assert_eq!(dst.len(), m * n, "gemm: output size");
    // Threads pay off from about a million multiply-adds (flex's own threshold is 192^3).
    let par =
        if m * n * k >= 1 << 20 { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
    gemm_block(dst, n, accumulate, 1.0, m, n, k, (a, a_rs, a_cs), (b, b_rs, b_cs), par);
}

/// `dst [m, n] (+)= scale a [m, k] b [k, n]` where `dst` has row stride `d_rs` (a block of a
/// wider matrix) and `a`, `b` are `(data, row stride, col stride)`.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_block(
    dst: &mut [f32],
    d_rs: usize,
    accumulate: bool,
    scale: f32,
    m: usize,
    n: usize,
    k: usize,
    a: (&[f32], usize, usize),
    b: (&[f32], usize, usize),
    par: gemm::Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * d_rs + n <= dst.len(), "gemm: output out of bounds");
    assert!(k == 0 || (m - 1) * a.1 + (k - 1) * a.2 < a.0.len(), "gemm: lhs out of bounds");
    assert!(k == 0 || (k - 1) * b.1 + (n - 1) * b.2 < b.0.len(), "gemm: rhs out of bounds");
    // SAFETY: the asserts above keep every index gemm forms inside the three slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            d_rs as isize,
            accumulate,
            a.0.as_ptr(),
            a.2 as isize,
            a.1 as isize,
            b.0.as_ptr(),
            b.2 as isize,
            b.1 as isize,
            if accumulate { 1.0 } else { 0.0 },
            scale,
            false,
            false,
            false,
            par,
        );
    }
}

/// `t`'s flex buffer, row-major (for a tensor [`kind_of`] found on flex).
pub(super) fn flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    dense(t.try_into_primitive::<burn::backend::Flex>().expect("a flex tensor"))
}

/// `t`'s autodiff handle (for a tensor [`kind_of`] found on autodiff flex).
pub(super) fn tracked<const D: usize>(t: Tensor<D>) -> Tracked {
    t.try_into_primitive::<burn::backend::Autodiff<burn::backend::Flex>>()
        .expect("an autodiff flex tensor")
}

/// An autodiff tensor on flex.
pub(super) type Tracked = <burn::tensor::Float as burn::tensor::BackendPrimitive<
    burn::backend::Autodiff<burn::backend::Flex>,
>>::Primitive;

/// A dense f32 tensor of shape `dims` over `v`.
pub(super) fn tensor(v: Vec<f32>, dims: &[usize]) -> FlexTensor {
    debug_assert_eq!(v.len(), dims.iter().product::<usize>());
    FlexTensor::new(
        Bytes::from_elems(v),
        Layout::contiguous(Shape::from(dims.to_vec())),
        DType::F32,
    )
}

/// Registers each parent's gradient (a parent that is not tracked, or a gradient not
/// computed, is `None`).
pub(super) fn register(
    parents: impl IntoIterator<Item = Option<NodeId>>,
    out: impl IntoIterator<Item = Option<FlexTensor>>,
    grads: &mut Gradients,
) {
    for (parent, grad) in parents.into_iter().zip(out) {
        if let (Some(id), Some(grad)) = (parent, grad) {
            grads.register::<burn::backend::Flex>(id, grad);
        }
    }
}

/// Which backend a set of tensors is on, for the fused path.
pub(super) enum On {
    Flex,
    AutodiffFlex,
    Other,
}

thread_local! {
    static REFERENCE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every op of this module taking burn's own ops on this thread, as it does on
/// a GPU device: the path `learner.device = "vulkan"` runs, checked on the CPU against the
/// fused one (`tests/psnet.rs`, `tests/device.rs`).
pub fn reference_ops<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            REFERENCE.with(|r| r.set(self.0));
        }
    }
    let _restore = Restore(REFERENCE.with(|r| r.replace(true)));
    f()
}

/// Where one tensor lives (`Other` also inside [`reference_ops`]).
pub(super) fn kind_of<const D: usize>(t: &Tensor<D>) -> On {
    if t.dtype() != DType::F32 || REFERENCE.with(|r| r.get()) {
        return On::Other;
    }
    match &t.clone().into_dispatch().kind {
        DispatchTensorKind::Flex(_) => On::Flex,
        DispatchTensorKind::Autodiff(inner) if matches!(**inner, DispatchTensorKind::Flex(_)) => {
            On::AutodiffFlex
        }
        _ => On::Other,
    }
}

/// Where an input and a layer's weight and optional bias live together.
pub(super) fn on_layer<const D: usize, const W: usize>(
    x: &Tensor<D>,
    w: &Tensor<W>,
    b: Option<&Tensor<1>>,
) -> On {
    let mut kinds = vec![kind_of(x), kind_of(w)];
    kinds.extend(b.map(kind_of));
    on(&kinds)
}

/// The common place of several tensors (`Other` when they differ).
pub(super) fn on(kinds: &[On]) -> On {
    if kinds.iter().all(|k| matches!(k, On::Flex)) {
        On::Flex
    } else if kinds.iter().all(|k| matches!(k, On::AutodiffFlex)) {
        On::AutodiffFlex
    } else {
        On::Other
    }
}

#[cfg(test)]
pub(super) mod test_util {
    /// Element-wise closeness, relative above magnitude 1.
    pub fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol * y.abs().max(1.0), "{what}[{i}]: {x} vs {y}");
        }
    }
}
