//! LayerNorm over the last axis: one row-parallel pass forward, one backward.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::LayerNorm;
use burn::tensor::Tensor;

use super::{On, dense, f32s, flex, on_layer, register, tensor, tracked};

/// The epsilon of every LayerNorm in the networks (burn's default), which the fused op, the
/// layers' configs and the ONNX exporter share.
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// A LayerNorm layer of width `d` with [`LAYER_NORM_EPS`], what [`layer_norm`] runs.
pub fn layer_norm_layer(d: usize, device: &burn::tensor::Device) -> LayerNorm {
    burn::nn::LayerNormConfig::new(d).with_epsilon(LAYER_NORM_EPS).init(device)
}

/// Rows per rayon task in the row-wise ops.
const ROW_CHUNK: usize = 256;

/// LayerNorm over rows of width `d`: returns `y`, and the normalised `xhat` and `1/std` per
/// row for the backward.
fn layer_norm_forward(
    x: &[f32],
    gamma: &[f32],
    beta: Option<&[f32]>,
    d: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    use rayon::prelude::*;
    let rows = x.len() / d;
    let mut y = vec![0.0; x.len()];
    let mut xhat = vec![0.0; x.len()];
    let mut rstd = vec![0.0; rows];
    y.par_chunks_mut(ROW_CHUNK * d)
        .zip(xhat.par_chunks_mut(ROW_CHUNK * d))
        .zip(rstd.par_chunks_mut(ROW_CHUNK))
        .zip(x.par_chunks(ROW_CHUNK * d))
        .for_each(|(((y, xh), rs), x)| {
            for (((y, xh), r), x) in y
                .chunks_exact_mut(d)
                .zip(xh.chunks_exact_mut(d))
                .zip(rs.iter_mut())
                .zip(x.chunks_exact(d))
            {
                let mean = x.iter().sum::<f32>() / d as f32;
                let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
                *r = 1.0 / (var + LAYER_NORM_EPS as f32).sqrt();
                for j in 0..d {
                    xh[j] = (x[j] - mean) * *r;
                    y[j] = xh[j] * gamma[j] + beta.map_or(0.0, |b| b[j]);
                }
            }
        });
    (y, xhat, rstd)
}

#[derive(Debug, Clone)]
struct LayerNormState {
    xhat: std::sync::Arc<Vec<f32>>,
    rstd: std::sync::Arc<Vec<f32>>,
    gamma: FlexTensor,
    d: usize,
    dims: Vec<usize>,
}

impl LayerNormState {
    /// dx = rstd (dxhat - mean(dxhat) - xhat mean(dxhat xhat)) with dxhat = dy gamma;
    /// dgamma = sum over rows of dy xhat; dbeta = sum over rows of dy.
    fn grads(&self, dy: &[f32]) -> [Vec<f32>; 3] {
        use rayon::prelude::*;
        let d = self.d;
        let gamma = f32s(&self.gamma);
        let mut dx = vec![0.0; dy.len()];
        let (dg, db) = dx
            .par_chunks_mut(ROW_CHUNK * d)
            .zip(dy.par_chunks(ROW_CHUNK * d))
            .zip(self.xhat.par_chunks(ROW_CHUNK * d))
            .zip(self.rstd.par_chunks(ROW_CHUNK))
            .map(|(((dx, dy), xh), rs)| {
                let (mut dg, mut db) = (vec![0.0f32; d], vec![0.0f32; d]);
                for (((dx, dy), xh), &r) in
                    dx.chunks_exact_mut(d).zip(dy.chunks_exact(d)).zip(xh.chunks_exact(d)).zip(rs)
                {
                    let (mut m1, mut m2) = (0.0f32, 0.0f32);
                    for j in 0..d {
                        let g = dy[j] * gamma[j];
                        m1 += g;
                        m2 += g * xh[j];
                        dg[j] += dy[j] * xh[j];
                        db[j] += dy[j];
                    }
                    let (m1, m2) = (m1 / d as f32, m2 / d as f32);
                    for j in 0..d {
                        dx[j] = r * (dy[j] * gamma[j] - m1 - xh[j] * m2);
                    }
                }
                (dg, db)
            })
            .reduce(
                || (vec![0.0; d], vec![0.0; d]),
                |(mut a, mut b), (c, e)| {
                    a.iter_mut().zip(&c).for_each(|(a, c)| *a += c);
                    b.iter_mut().zip(&e).for_each(|(b, e)| *b += e);
                    (a, b)
                },
            );
        [dx, dg, db]
    }
}

#[derive(Debug)]
struct LayerNormBackward;

fn register_ln(
    st: &LayerNormState,
    g: FlexTensor,
    parents: Vec<Option<burn::backend::autodiff::NodeId>>,
    grads: &mut Gradients,
) {
    let g = dense(g);
    let [dx, dg, db] = st.grads(f32s(&g));
    register(
        parents,
        [tensor(dx, &st.dims), tensor(dg, &[st.d]), tensor(db, &[st.d])].map(Some),
        grads,
    );
}

impl Backward<Flex, 3> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<LayerNormState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        register_ln(
            &ops.state,
            g,
            ops.parents.into_iter().map(|p| p.map(|n| n.id)).collect(),
            grads,
        );
    }
}

impl Backward<Flex, 2> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<LayerNormState, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        register_ln(
            &ops.state,
            g,
            ops.parents.into_iter().map(|p| p.map(|n| n.id)).collect(),
            grads,
        );
    }
}

/// burn's `LayerNorm` over the last axis of `x` (built with [`LAYER_NORM_EPS`]), as one
/// row-parallel pass forward and one backward on flex.
pub fn layer_norm<const D: usize>(norm: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let gamma = norm.gamma.val();
    let beta = norm.beta.as_ref().map(|b| b.val());
    let dims = x.dims();
    let d = dims[D - 1];
    assert_eq!(gamma.dims(), [d], "layer norm: gamma width");
    match on_layer(&x, &gamma, beta.as_ref()) {
        On::Flex => {
            let x = flex(x);
            let g = flex(gamma);
            let b = beta.map(flex);
            let (y, _, _) = layer_norm_forward(f32s(&x), f32s(&g), b.as_ref().map(f32s), d);
            Tensor::from_primitive::<Flex>(tensor(y, &dims))
        }
        On::AutodiffFlex => {
            let x = tracked(x);
            let g = tracked(gamma);
            let gd = dense(g.primitive().clone());
            let b = beta.map(tracked);
            let bd = b.as_ref().map(|b| dense(b.primitive().clone()));
            let (y, xhat, rstd) = layer_norm_forward(
                f32s(&dense(x.primitive().clone())),
                f32s(&gd),
                bd.as_ref().map(f32s),
                d,
            );
            let y = tensor(y, &dims);
            let st = LayerNormState {
                xhat: std::sync::Arc::new(xhat),
                rstd: std::sync::Arc::new(rstd),
                gamma: gd,
                d,
                dims: dims.to_vec(),
            };
            let out = match b {
                Some(b) => {
                    match <LayerNormBackward as Backward<Flex, 3>>::prepare::<NoCheckpointing>(
                        LayerNormBackward,
                        [x.node(), g.node(), b.node()],
                    )
                    .compute_bound()
                    .stateful()
                    {
                        OpsKind::Tracked(prep) => prep.finish(st, y),
                        OpsKind::UnTracked(prep) => prep.finish(y),
                    }
                }
                None => match <LayerNormBackward as Backward<Flex, 2>>::prepare::<NoCheckpointing>(
                    LayerNormBackward,
                    [x.node(), g.node()],
                )
                .compute_bound()
                .stateful()
                {
                    OpsKind::Tracked(prep) => prep.finish(st, y),
                    OpsKind::UnTracked(prep) => prep.finish(y),
                },
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        On::Other => norm.forward(x),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::test_util::close;
    use burn::tensor::{Device, TensorData};

    /// The fused LayerNorm against burn's: output and the gradients of input, gamma and beta.
    #[test]
    fn fused_layer_norm_matches_burn() {
        let device = Device::flex().autodiff();
        let mut norm = layer_norm_layer(16, &device);
        // Non-trivial gamma and beta (burn starts them at 1 and 0).
        norm.gamma = burn::module::Param::from_tensor(Tensor::from_data(
            TensorData::new((0..16).map(|i| 0.5 + i as f32 * 0.1).collect::<Vec<f32>>(), [16]),
            &device,
        ));
        norm.beta = Some(burn::module::Param::from_tensor(Tensor::from_data(
            TensorData::new((0..16).map(|i| i as f32 * 0.05 - 0.3).collect::<Vec<f32>>(), [16]),
            &device,
        )));
        let vals: Vec<f32> =
            (0..5 * 3 * 16).map(|i| ((i * 7919 % 89) as f32 - 44.0) * 0.05).collect();
        let run = |fused: bool| {
            let x = Tensor::<3>::from_data(TensorData::new(vals.clone(), [5, 3, 16]), &device)
                .require_grad();
            let y = if fused { layer_norm(&norm, x.clone()) } else { norm.forward(x.clone()) };
            let wts = Tensor::<3>::from_data(
                TensorData::new(
                    (0..5 * 3 * 16).map(|i| (i % 9) as f32 - 4.0).collect::<Vec<f32>>(),
                    [5, 3, 16],
                ),
                &device,
            );
            let g = (y.clone() * wts).sum().backward();
            let v1 = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().unwrap();
            let grads = [
                x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap(),
                v1(norm.gamma.grad(&g).unwrap()),
                v1(norm.beta.as_ref().unwrap().grad(&g).unwrap()),
            ];
            (y.into_data().try_to_vec::<f32>().unwrap(), grads)
        };
        let (a, r) = (run(true), run(false));
        close(&a.0, &r.0, 1e-5, "y");
        for (i, name) in ["dx", "dgamma", "dbeta"].iter().enumerate() {
            close(&a.1[i], &r.1[i], 1e-4, name);
        }
    }
}
