//! The dense layer `x W + b`: one gemm into a buffer that starts as the broadcast bias;
//! the backward is two strided gemms (no transposed copies) and a column sum.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::Linear;
use burn::tensor::Tensor;

use super::{On, dense, f32s, flex, gemm_into, on_layer, register, tensor, tracked};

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
    tensor(out, &[m, n])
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
            tensor(dx, &[m, k])
        });
        // dW = x^T g: x^T [k, m] is x read with strides (1, k).
        let dw = want[1].then(|| {
            let mut dw = vec![0.0; k * n];
            gemm_into(&mut dw, false, k, n, m, f32s(&self.x), 1, k, gs, n, 1);
            tensor(dw, &[k, n])
        });
        let db = want[2].then(|| {
            let mut db = vec![0.0f32; n];
            for row in gs.chunks_exact(n) {
                db.iter_mut().zip(row).for_each(|(d, &r)| *d += r);
            }
            tensor(db, &[n])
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
        register(ops.parents.map(|p| p.map(|n| n.id)), out, grads);
    }
}

impl Backward<Flex, 2> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<LinearState, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        let [px, pw] = ops.parents;
        let [dx, dw, _] = ops.state.grads(g, [px.is_some(), pw.is_some(), false]);
        register([px, pw].map(|p| p.map(|n| n.id)), [dx, dw], grads);
    }
}

fn linear_2d(x: Tensor<2>, w: Tensor<2>, b: Option<Tensor<1>>) -> Tensor<2> {
    match on_layer(&x, &w, b.as_ref()) {
        On::Flex => {
            let x = flex(x);
            let w = flex(w);
            let b = b.map(flex);
            Tensor::from_primitive::<Flex>(linear_forward(&x, &w, b.as_ref()))
        }
        On::AutodiffFlex => {
            let x = tracked(x);
            let w = tracked(w);
            let state =
                LinearState { x: dense(x.primitive().clone()), w: dense(w.primitive().clone()) };
            let out = match b {
                Some(b) => {
                    let b = tracked(b);
                    let y = linear_forward(&state.x, &state.w, Some(&dense(b.primitive().clone())));
                    match <LinearBackward as Backward<Flex, 3>>::prepare::<NoCheckpointing>(
                        LinearBackward,
                        [x.node(), w.node(), b.node()],
                    )
                    .compute_bound()
                    .stateful()
                    {
                        OpsKind::Tracked(prep) => prep.finish(state, y),
                        OpsKind::UnTracked(prep) => prep.finish(y),
                    }
                }
                None => {
                    let y = linear_forward(&state.x, &state.w, None);
                    match <LinearBackward as Backward<Flex, 2>>::prepare::<NoCheckpointing>(
                        LinearBackward,
                        [x.node(), w.node()],
                    )
                    .compute_bound()
                    .stateful()
                    {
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
    use crate::fused::test_util::close;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, TensorData};
    /// The fused dense layer against `Linear::forward`: outputs and the gradients of input,
    /// weight and bias, for a rank-3 input read through a transpose (strided), with and without
    /// a bias, and without autodiff.
    #[test]
    fn fused_linear_matches_burn_linear() {
        let device = Device::flex().autodiff();
        for bias in [true, false] {
            let layer = LinearConfig::new(24, 40).with_bias(bias).init(&device);
            let vals: Vec<f32> =
                (0..3 * 24 * 7).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.02).collect();
            let run = |fused: bool| {
                let x = Tensor::<3>::from_data(TensorData::new(vals.clone(), [3, 24, 7]), &device)
                    .require_grad();
                let xt = x.clone().swap_dims(1, 2); // [3, 7, 24], strided
                let y = if fused { linear(&layer, xt) } else { layer.forward(xt) };
                // A loss that weights each output differently.
                let wts = Tensor::<3>::from_data(
                    TensorData::new(
                        (0..3 * 7 * 40).map(|i| (i % 13) as f32 - 6.0).collect::<Vec<f32>>(),
                        [3, 7, 40],
                    ),
                    &device,
                );
                let g = (y.clone() * wts).sum().backward();
                let gx = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
                let gw = layer.weight.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
                let gb = layer
                    .bias
                    .as_ref()
                    .map(|b| b.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap());
                (y.into_data().try_to_vec::<f32>().unwrap(), gx, gw, gb)
            };
            let (a, b) = (run(true), run(false));
            close(&a.0, &b.0, 1e-5, "y");
            close(&a.1, &b.1, 1e-4, "dx");
            close(&a.2, &b.2, 1e-4, "dW");
            assert_eq!(a.3.is_some(), bias);
            if let (Some(x), Some(y)) = (&a.3, &b.3) {
                close(x, y, 1e-4, "db");
            }
            let plain = LinearConfig::new(24, 40).with_bias(bias).init(&Device::flex());
            let x = Tensor::<2>::from_data(
                TensorData::new(vals[..24 * 7 * 2].to_vec(), [14, 24]),
                &Device::flex(),
            );
            close(
                &linear(&plain, x.clone()).into_data().try_to_vec::<f32>().unwrap(),
                &plain.forward(x).into_data().try_to_vec::<f32>().unwrap(),
                1e-5,
                "y without autodiff",
            );
        }
    }
}
