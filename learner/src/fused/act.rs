//! ELU, sigmoid and tanh: one vectorised pass forward, a backward from the saved output
//! (ELU: y + 1 below zero; sigmoid: y (1 - y); tanh: 1 - y^2).
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{Tensor, activation};

use super::{On, dense, f32s, flex, kind_of, tensor, tracked};
use crate::kernels;

/// Which activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    Elu,
    Sigmoid,
    Tanh,
}

/// Element-wise work above twice this many elements is split across rayon's threads.
const PAR_CHUNK: usize = 1 << 15;

impl Act {
    fn forward(self, x: &mut [f32]) {
        use rayon::prelude::*;
        if x.len() > 2 * PAR_CHUNK {
            return x.par_chunks_mut(PAR_CHUNK).for_each(|c| self.forward(c));
        }
        match self {
            Act::Elu => kernels::elu_inplace(x),
            Act::Sigmoid => kernels::sigmoid_inplace(x),
            Act::Tanh => kernels::tanh_inplace(x),
        }
    }

    /// `g <- g * f'(x)`, written with the output `y = f(x)`.
    fn backward(self, y: &[f32], g: &mut [f32]) {
        use rayon::prelude::*;
        assert_eq!(y.len(), g.len(), "{self:?} backward: output and gradient lengths differ");
        if g.len() > 2 * PAR_CHUNK {
            return g
                .par_chunks_mut(PAR_CHUNK)
                .zip(y.par_chunks(PAR_CHUNK))
                .for_each(|(g, y)| self.backward(y, g));
        }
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
fn map_flex(t: FlexTensor, f: impl FnOnce(&mut [f32])) -> FlexTensor {
    let mut t = dense(t);
    let n = t.layout().num_elements();
    if t.layout().start_offset() == 0
        && let Some(s) = t.try_storage_mut::<f32>()
    {
        f(&mut s[..n]);
        return t;
    }
    let mut v = f32s(&t).to_vec();
    f(&mut v);
    tensor(v, t.layout().shape())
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
    match kind_of(&x) {
        On::Flex => Tensor::from_primitive::<Flex>(map_flex(flex(x), |s| act.forward(s))),
        On::AutodiffFlex => {
            let t = tracked(x);
            let out = match ActBackward(act)
                .prepare::<NoCheckpointing>([t.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => {
                    let y = map_flex(t.into_primitive(), |s| act.forward(s));
                    prep.finish(y.clone(), y)
                }
                OpsKind::UnTracked(prep) => {
                    prep.finish(map_flex(t.into_primitive(), |s| act.forward(s)))
                }
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        On::Other => act.reference(x),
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    /// Values and gradients of the fused ops against burn's own, with and without autodiff.
    #[test]
    fn fused_activations_match_burn_forward_and_backward() {
        let device = Device::flex().autodiff();
        let vals: Vec<f32> = (0..600).map(|i| (i as f32 - 300.0) * 0.037).collect();
        for act in [Act::Elu, Act::Sigmoid, Act::Tanh] {
            let x = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &device)
                .require_grad();
            // A non-contiguous input too (the transpose), and a shared one (x is used twice).
            let y = apply(act, x.clone().swap_dims(0, 1)) * x.clone().swap_dims(0, 1);
            let g = y.clone().sum().backward();
            let gx = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();

            let xr = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &device)
                .require_grad();
            let yr = act.reference(xr.clone().swap_dims(0, 1)) * xr.clone().swap_dims(0, 1);
            let gr = yr.clone().sum().backward();
            let gxr = xr.grad(&gr).unwrap().into_data().try_to_vec::<f32>().unwrap();

            let (a, b) = (
                y.into_data().try_to_vec::<f32>().unwrap(),
                yr.into_data().try_to_vec::<f32>().unwrap(),
            );
            for i in 0..a.len() {
                assert!(
                    (a[i] - b[i]).abs() <= 2e-6 * b[i].abs().max(1.0),
                    "{act:?} value {i}: {} vs {}",
                    a[i],
                    b[i]
                );
                assert!(
                    (gx[i] - gxr[i]).abs() <= 2e-5 * gxr[i].abs().max(1.0),
                    "{act:?} grad {i}: {} vs {}",
                    gx[i],
                    gxr[i]
                );
            }
            // Without autodiff.
            let plain =
                Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &Device::flex());
            let p = apply(act, plain.clone()).into_data().try_to_vec::<f32>().unwrap();
            let pr = act.reference(plain).into_data().try_to_vec::<f32>().unwrap();
            assert!(
                p.iter().zip(&pr).all(|(a, b)| (a - b).abs() <= 2e-6 * b.abs().max(1.0)),
                "{act:?} without autodiff"
            );
        }
    }
}
