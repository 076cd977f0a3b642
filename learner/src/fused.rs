//! The dense layer, ELU, sigmoid and tanh as custom autodiff ops on burn's flex backend.
//!
//! [`linear`]: `x W + b` as one gemm into a buffer that starts as the broadcast bias, and a
//! backward of two strided gemms (no transposed copies) and a column sum. burn's `Linear`
//! runs a matmul and then a broadcast add, and flex's matmul output (`FlexTensor::empty`)
//! is a zeroed `Vec<u8>` that `Bytes::from_bytes_vec` then copies once more to raise its
//! alignment: in the PS-Net step those zero-fills and copies (memset, memmove and the page
//! faults of fresh buffers) took about a quarter of the time.
//!
//! burn composes these from several element-wise ops (ELU is five here: relu, sub, exp, sub,
//! add, each a pass over memory and a node in the autodiff graph), evaluates `exp` with one
//! libm call per element, and recomputes the activation in the backward pass. Here each is one
//! vectorised pass forward ([`crate::kernels`]) and one backward that reads the saved output
//! (ELU: y + 1 below zero; sigmoid: y (1 - y); tanh: 1 - y^2).
//!
//! A tensor on any other backend (or a quantised one) takes burn's own ops, so the model code
//! calls [`elu`], [`sigmoid`] and [`tanh`] without knowing where it runs.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{Autodiff, DispatchTensorKind, Flex};
use burn::nn::Linear;
use burn::tensor::{activation, Bytes, DType, Shape, Tensor};

use crate::kernels;

/// Which activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    Elu,
    Sigmoid,
    Tanh,
}

impl Act {
    fn forward(self, x: &mut [f32]) {
        match self {
            Act::Elu => kernels::elu_inplace(x),
            Act::Sigmoid => kernels::sigmoid_inplace(x),
            Act::Tanh => kernels::tanh_inplace(x),
        }
    }

    /// `g <- g * f'(x)`, written with the output `y = f(x)`.
    fn backward(self, y: &[f32], g: &mut [f32]) {
        assert_eq!(y.len(), g.len(), "{self:?} backward: output and gradient lengths differ");
        match self {
            Act::Elu => kernels::elu_backward_inplace(y, g),
            Act::Sigmoid => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= y * (1.0 - y)),
            Act::Tanh => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= 1.0 - y * y),
        }
    }

    /// burn's own op, for tensors not on flex.
    fn reference<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Act::Elu => {
                // min(x, 0) = x - relu(x): exp never sees a positive argument.
                let r = activation::relu(x.clone());
                r.clone() + ((x - r).exp() - 1.0)
            }
            Act::Sigmoid => activation::sigmoid(x),
            Act::Tanh => x.tanh(),
        }
    }
}

/// Applies `f` to a row-major copy of `t`'s elements, in place when `t` owns its buffer.
fn map_flex(mut t: FlexTensor, f: impl FnOnce(&mut [f32])) -> FlexTensor {
    assert_eq!(t.dtype(), DType::F32, "fused activations run on f32 tensors");
    let n = t.layout().num_elements();
    if t.is_contiguous() && t.layout().start_offset() == 0 {
        if let Some(s) = t.try_storage_mut::<f32>() {
            f(&mut s[..n]);
            return t;
        }
    }
    let shape = t.layout().shape().clone();
    let mut v = match t.as_slice::<f32>() {
        Some(s) => s.to_vec(),
        None => t.to_contiguous().as_slice::<f32>().expect("a contiguous copy").to_vec(),
    };
    f(&mut v);
    FlexTensor::new(Bytes::from_elems(v), Layout::contiguous(shape), DType::F32)
}

/// The backward step: the saved output and which activation.
#[derive(Debug)]
struct ActBackward(Act);

impl Backward<Flex, 1> for ActBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<FlexTensor, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let y = ops.state;
        unary::<Flex, _>(ops.parents, ops.node, grads, |g| {
            let ys = y.as_slice::<f32>().expect("the saved output is contiguous");
            map_flex(g, |gs| self.0.backward(ys, gs))
        });
    }
}

fn apply<const D: usize>(act: Act, x: Tensor<D>) -> Tensor<D> {
    if x.dtype() != DType::F32 {
        return act.reference(x);
    }
    let d = x.into_dispatch();
    match &d.kind {
        DispatchTensorKind::Flex(_) => {
            let t = Tensor::<D>::from_dispatch(d).try_into_primitive::<Flex>().expect("a flex tensor");
            Tensor::from_primitive::<Flex>(map_flex(t, |s| act.forward(s)))
        }
        DispatchTensorKind::Autodiff(inner) if matches!(**inner, DispatchTensorKind::Flex(_)) => {
            let t = Tensor::<D>::from_dispatch(d).try_into_primitive::<Autodiff<Flex>>().expect("an autodiff flex tensor");
            let out = match ActBackward(act).prepare::<NoCheckpointing>([t.node()]).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let y = map_flex(t.into_primitive(), |s| act.forward(s));
                    prep.finish(y.clone(), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(map_flex(t.into_primitive(), |s| act.forward(s))),
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        _ => act.reference(Tensor::from_dispatch(d)),
    }
}

/// ELU (alpha 1): x if x > 0 else e^x - 1.
pub fn elu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    apply(Act::Elu, x)
}

/// Logistic sigmoid.
pub fn sigmoid<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    apply(Act::Sigmoid, x)
}

/// Hyperbolic tangent.
pub fn tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    apply(Act::Tanh, x)
}

/// A row-major f32 view of `t` (a copy only when `t` is strided).
fn dense(t: FlexTensor) -> FlexTensor {
    assert_eq!(t.dtype(), DType::F32, "fused ops run on f32 tensors");
    if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() }
}

fn f32s(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a dense tensor")
}

fn tensor_2d(v: Vec<f32>, rows: usize, cols: usize) -> FlexTensor {
    debug_assert_eq!(v.len(), rows * cols);
    FlexTensor::new(Bytes::from_elems(v), Layout::contiguous(Shape::from(vec![rows, cols])), DType::F32)
}

/// `dst [m, n] (+)= a [m, k] b [k, n]` with element strides `(row, col)` for `a` and `b`;
/// `dst` is row-major. `accumulate` adds to what `dst` holds.
#[allow(clippy::too_many_arguments)]
fn gemm_into(dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize, a: &[f32], a_rs: usize, a_cs: usize, b: &[f32], b_rs: usize, b_cs: usize) {
    assert_eq!(dst.len(), m * n, "gemm: output size");
    assert!(m == 0 || k == 0 || (m - 1) * a_rs + (k - 1) * a_cs < a.len(), "gemm: lhs out of bounds");
    assert!(k == 0 || n == 0 || (k - 1) * b_rs + (n - 1) * b_cs < b.len(), "gemm: rhs out of bounds");
    // Threads only pay off for large products (flex's own threshold).
    let par = if m * n * k >= 192 * 192 * 192 { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
    // SAFETY: the asserts above keep every index gemm forms inside the three slices.
    unsafe {
        gemm::gemm(
            m, n, k,
            dst.as_mut_ptr(), 1, n as isize,
            accumulate,
            a.as_ptr(), a_cs as isize, a_rs as isize,
            b.as_ptr(), b_cs as isize, b_rs as isize,
            if accumulate { 1.0 } else { 0.0 }, 1.0,
            false, false, false,
            par,
        );
    }
}

/// `x [m, k] W [k, n] + b [n]` on dense flex tensors.
fn linear_forward(x: &FlexTensor, w: &FlexTensor, b: Option<&FlexTensor>) -> FlexTensor {
    let (xs, ws) = (x.layout().shape(), w.layout().shape());
    let (m, k, n) = (xs[0], xs[1], ws[1]);
    assert_eq!(ws[0], k, "linear: input width {k} but weight {:?}", ws);
    let mut out = Vec::with_capacity(m * n);
    match b {
        Some(b) => {
            let bias = f32s(b);
            assert_eq!(bias.len(), n, "linear: bias length");
            for _ in 0..m {
                out.extend_from_slice(bias);
            }
        }
        None => out.resize(m * n, 0.0),
    }
    gemm_into(&mut out, b.is_some(), m, n, k, f32s(x), k, 1, f32s(w), n, 1);
    tensor_2d(out, m, n)
}

/// What the backward needs: the input and the weight (shared buffers, not copies).
#[derive(Debug, Clone)]
struct LinearState {
    x: FlexTensor,
    w: FlexTensor,
}

impl LinearState {
    /// The gradients of input, weight and bias from the output's gradient `g [m, n]`, each
    /// only when asked for.
    fn grads(&self, g: FlexTensor, want: [bool; 3]) -> [Option<FlexTensor>; 3] {
        let g = dense(g);
        let (xs, ws) = (self.x.layout().shape(), self.w.layout().shape());
        let (m, k, n) = (xs[0], xs[1], ws[1]);
        let gs = f32s(&g);
        // dx = g W^T: W^T [n, k] is W read with strides (1, n).
        let dx = want[0].then(|| {
            let mut dx = vec![0.0; m * k];
            gemm_into(&mut dx, false, m, k, n, gs, n, 1, f32s(&self.w), 1, n);
            tensor_2d(dx, m, k)
        });
        // dW = x^T g: x^T [k, m] is x read with strides (1, k).
        let dw = want[1].then(|| {
            let mut dw = vec![0.0; k * n];
            gemm_into(&mut dw, false, k, n, m, f32s(&self.x), 1, k, gs, n, 1);
            tensor_2d(dw, k, n)
        });
        let db = want[2].then(|| {
            let mut db = vec![0.0f32; n];
            for row in gs.chunks_exact(n) {
                db.iter_mut().zip(row).for_each(|(d, &r)| *d += r);
            }
            FlexTensor::new(Bytes::from_elems(db), Layout::contiguous(Shape::from(vec![n])), DType::F32)
        });
        [dx, dw, db]
    }
}

#[derive(Debug)]
struct LinearBackward;

impl Backward<Flex, 3> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<LinearState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let want = ops.parents.each_ref().map(Option::is_some);
        let out = ops.state.grads(g, want);
        for (parent, grad) in ops.parents.into_iter().zip(out) {
            if let (Some(node), Some(grad)) = (parent, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

impl Backward<Flex, 2> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<LinearState, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let [px, pw] = ops.parents;
        let [dx, dw, _] = ops.state.grads(g, [px.is_some(), pw.is_some(), false]);
        for (parent, grad) in [(px, dx), (pw, dw)] {
            if let (Some(node), Some(grad)) = (parent, grad) {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

/// Which backend a set of tensors is on, for the fused path.
enum On {
    Flex,
    AutodiffFlex,
    Other,
}

fn on(ts: &[&Tensor<2>]) -> On {
    let kind = |t: &Tensor<2>| match &t.clone().into_dispatch().kind {
        DispatchTensorKind::Flex(_) => On::Flex,
        DispatchTensorKind::Autodiff(inner) if matches!(**inner, DispatchTensorKind::Flex(_)) => On::AutodiffFlex,
        _ => On::Other,
    };
    if ts.iter().any(|t| t.dtype() != DType::F32) {
        return On::Other;
    }
    match ts.iter().map(|t| kind(t)).collect::<Vec<_>>().as_slice() {
        k if k.iter().all(|k| matches!(k, On::Flex)) => On::Flex,
        k if k.iter().all(|k| matches!(k, On::AutodiffFlex)) => On::AutodiffFlex,
        _ => On::Other,
    }
}

fn linear_2d(x: Tensor<2>, w: Tensor<2>, b: Option<Tensor<1>>) -> Tensor<2> {
    let b2 = b.as_ref().map(|b| b.clone().unsqueeze::<2>());
    let mut all = vec![&x, &w];
    all.extend(b2.as_ref());
    match on(&all) {
        On::Flex => {
            let x = dense(x.try_into_primitive::<Flex>().expect("flex"));
            let w = dense(w.try_into_primitive::<Flex>().expect("flex"));
            let b = b.map(|b| dense(b.try_into_primitive::<Flex>().expect("flex")));
            Tensor::from_primitive::<Flex>(linear_forward(&x, &w, b.as_ref()))
        }
        On::AutodiffFlex => {
            let x = x.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
            let w = w.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
            let state = LinearState { x: dense(x.primitive().clone()), w: dense(w.primitive().clone()) };
            let out = match b {
                Some(b) => {
                    let b = b.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
                    let y = linear_forward(&state.x, &state.w, Some(&dense(b.primitive().clone())));
                    match <LinearBackward as Backward<Flex, 3>>::prepare::<NoCheckpointing>(LinearBackward, [x.node(), w.node(), b.node()]).compute_bound().stateful() {
                        OpsKind::Tracked(prep) => prep.finish(state, y),
                        OpsKind::UnTracked(prep) => prep.finish(y),
                    }
                }
                None => {
                    let y = linear_forward(&state.x, &state.w, None);
                    match <LinearBackward as Backward<Flex, 2>>::prepare::<NoCheckpointing>(LinearBackward, [x.node(), w.node()]).compute_bound().stateful() {
                        OpsKind::Tracked(prep) => prep.finish(state, y),
                        OpsKind::UnTracked(prep) => prep.finish(y),
                    }
                }
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        On::Other => {
            let y = x.matmul(w);
            match b {
                Some(b) => y + b.unsqueeze(),
                None => y,
            }
        }
    }
}

/// burn's `Linear` layer applied to `x [..., in]` -> `[..., out]` (same parameters, same
/// maths as `Linear::forward`), through the fused op on flex.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let dims = x.dims();
    let k = dims[D - 1];
    let m = dims[..D - 1].iter().product::<usize>();
    let w = layer.weight.val();
    let n = w.dims()[1];
    let y = linear_2d(x.reshape([m, k]), w, layer.bias.as_ref().map(|b| b.val()));
    let mut out = dims;
    out[D - 1] = n;
    y.reshape(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, TensorData};

    fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol * y.abs().max(1.0), "{what}[{i}]: {x} vs {y}");
        }
    }

    /// The fused dense layer against `Linear::forward`: outputs and the gradients of input,
    /// weight and bias, for a rank-3 input read through a transpose (strided), with and without
    /// a bias, and without autodiff.
    #[test]
    fn fused_linear_matches_burn_linear() {
        let device = Device::default().autodiff();
        for bias in [true, false] {
            let layer = LinearConfig::new(24, 40).with_bias(bias).init(&device);
            let vals: Vec<f32> = (0..3 * 24 * 7).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.02).collect();
            let run = |fused: bool| {
                let x = Tensor::<3>::from_data(TensorData::new(vals.clone(), [3, 24, 7]), &device).require_grad();
                let xt = x.clone().swap_dims(1, 2); // [3, 7, 24], strided
                let y = if fused { linear(&layer, xt) } else { layer.forward(xt) };
                // A loss that weights each output differently.
                let wts = Tensor::<3>::from_data(TensorData::new((0..3 * 7 * 40).map(|i| (i % 13) as f32 - 6.0).collect::<Vec<f32>>(), [3, 7, 40]), &device);
                let g = (y.clone() * wts).sum().backward();
                let gx = x.grad(&g).unwrap().into_data().to_vec::<f32>().unwrap();
                let gw = layer.weight.grad(&g).unwrap().into_data().to_vec::<f32>().unwrap();
                let gb = layer.bias.as_ref().map(|b| b.grad(&g).unwrap().into_data().to_vec::<f32>().unwrap());
                (y.into_data().to_vec::<f32>().unwrap(), gx, gw, gb)
            };
            let (a, b) = (run(true), run(false));
            close(&a.0, &b.0, 1e-5, "y");
            close(&a.1, &b.1, 1e-4, "dx");
            close(&a.2, &b.2, 1e-4, "dW");
            assert_eq!(a.3.is_some(), bias);
            if let (Some(x), Some(y)) = (&a.3, &b.3) {
                close(x, y, 1e-4, "db");
            }
            let plain = LinearConfig::new(24, 40).with_bias(bias).init(&Device::default());
            let x = Tensor::<2>::from_data(TensorData::new(vals[..24 * 7 * 2].to_vec(), [14, 24]), &Device::default());
            close(&linear(&plain, x.clone()).into_data().to_vec::<f32>().unwrap(), &plain.forward(x).into_data().to_vec::<f32>().unwrap(), 1e-5, "y without autodiff");
        }
    }

    /// Values and gradients of the fused ops against burn's own, with and without autodiff.
    #[test]
    fn fused_activations_match_burn_forward_and_backward() {
        let device = Device::default().autodiff();
        let vals: Vec<f32> = (0..600).map(|i| (i as f32 - 300.0) * 0.037).collect();
        for act in [Act::Elu, Act::Sigmoid, Act::Tanh] {
            let x = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &device).require_grad();
            // A non-contiguous input too (the transpose), and a shared one (x is used twice).
            let y = apply(act, x.clone().swap_dims(0, 1)) * x.clone().swap_dims(0, 1);
            let g = y.clone().sum().backward();
            let gx = x.grad(&g).unwrap().into_data().to_vec::<f32>().unwrap();

            let xr = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &device).require_grad();
            let yr = act.reference(xr.clone().swap_dims(0, 1)) * xr.clone().swap_dims(0, 1);
            let gr = yr.clone().sum().backward();
            let gxr = xr.grad(&gr).unwrap().into_data().to_vec::<f32>().unwrap();

            let (a, b) = (y.into_data().to_vec::<f32>().unwrap(), yr.into_data().to_vec::<f32>().unwrap());
            for i in 0..a.len() {
                assert!((a[i] - b[i]).abs() <= 2e-6 * b[i].abs().max(1.0), "{act:?} value {i}: {} vs {}", a[i], b[i]);
                assert!((gx[i] - gxr[i]).abs() <= 2e-5 * gxr[i].abs().max(1.0), "{act:?} grad {i}: {} vs {}", gx[i], gxr[i]);
            }
            // Without autodiff.
            let plain = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &Device::default());
            let p = apply(act, plain.clone()).into_data().to_vec::<f32>().unwrap();
            let pr = act.reference(plain).into_data().to_vec::<f32>().unwrap();
            assert!(p.iter().zip(&pr).all(|(a, b)| (a - b).abs() <= 2e-6 * b.abs().max(1.0)), "{act:?} without autodiff");
        }
    }
}
