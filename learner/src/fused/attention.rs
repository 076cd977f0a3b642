//! Multi-head scaled dot-product attention with the heads as column blocks (no head
//! transposes): per sequence and head two gemms forward, four backward, the softmax between.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::{Tensor, activation};

use super::{On, dense, f32s, flex, gemm_block, kind_of, on, register, tensor, tracked};
use crate::kernels;

/// Sizes of one attention call: `q [b, lq, heads * dh]`, `k, v [b, lk, heads * dh]`.
#[derive(Debug, Clone, Copy)]
struct AttnDims {
    b: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    dh: usize,
}

impl AttnDims {
    fn d(&self) -> usize {
        self.heads * self.dh
    }
}

/// Scaled dot-product attention with the heads as column blocks of `d` (no head transposes):
/// returns the context `[b, lq, d]` and the attention weights `[b, heads, lq, lk]`.
fn attention_forward(q: &[f32], k: &[f32], v: &[f32], s: AttnDims) -> (Vec<f32>, Vec<f32>) {
    use rayon::prelude::*;
    let (d, dh, lq, lk) = (s.d(), s.dh, s.lq, s.lk);
    let scale = 1.0 / (dh as f32).sqrt();
    let mut ctx = vec![0.0; s.b * lq * d];
    let mut p = vec![0.0; s.b * s.heads * lq * lk];
    ctx.par_chunks_mut(lq * d).zip(p.par_chunks_mut(s.heads * lq * lk)).enumerate().for_each(
        |(bi, (ctx, p))| {
            let (qb, kb, vb) = (
                &q[bi * lq * d..(bi + 1) * lq * d],
                &k[bi * lk * d..(bi + 1) * lk * d],
                &v[bi * lk * d..(bi + 1) * lk * d],
            );
            for h in 0..s.heads {
                let ph = &mut p[h * lq * lk..(h + 1) * lq * lk];
                // S = scale q_h k_h^T
                gemm_block(
                    ph,
                    lk,
                    false,
                    scale,
                    lq,
                    lk,
                    dh,
                    (&qb[h * dh..], d, 1),
                    (&kb[h * dh..], 1, d),
                    gemm::Parallelism::None,
                );
                for row in ph.chunks_exact_mut(lk) {
                    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
                    let mut sum = 0.0;
                    for x in row.iter_mut() {
                        *x = kernels::exp(*x - max);
                        sum += *x;
                    }
                    let inv = 1.0 / sum;
                    row.iter_mut().for_each(|x| *x *= inv);
                }
                // O_h = P v_h, into the head's columns of the context.
                gemm_block(
                    &mut ctx[h * dh..],
                    d,
                    false,
                    1.0,
                    lq,
                    dh,
                    lk,
                    (ph, lk, 1),
                    (&vb[h * dh..], d, 1),
                    gemm::Parallelism::None,
                );
            }
        },
    );
    (ctx, p)
}

/// The gradients of q, k and v from the context's gradient `g [b, lq, d]`.
fn attention_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    p: &[f32],
    g: &[f32],
    s: AttnDims,
) -> [Vec<f32>; 3] {
    use rayon::prelude::*;
    let (d, dh, lq, lk) = (s.d(), s.dh, s.lq, s.lk);
    let scale = 1.0 / (dh as f32).sqrt();
    let mut dq = vec![0.0; s.b * lq * d];
    let mut dk = vec![0.0; s.b * lk * d];
    let mut dv = vec![0.0; s.b * lk * d];
    dq.par_chunks_mut(lq * d)
        .zip(dk.par_chunks_mut(lk * d))
        .zip(dv.par_chunks_mut(lk * d))
        .enumerate()
        .for_each(|(bi, ((dq, dk), dv))| {
            let (qb, kb, vb, gb) = (
                &q[bi * lq * d..(bi + 1) * lq * d],
                &k[bi * lk * d..(bi + 1) * lk * d],
                &v[bi * lk * d..(bi + 1) * lk * d],
                &g[bi * lq * d..(bi + 1) * lq * d],
            );
            let mut ds = vec![0.0; lq * lk];
            for h in 0..s.heads {
                let ph = &p[(bi * s.heads + h) * lq * lk..(bi * s.heads + h + 1) * lq * lk];
                // dV_h = P^T dO_h
                gemm_block(
                    &mut dv[h * dh..],
                    d,
                    false,
                    1.0,
                    lk,
                    dh,
                    lq,
                    (ph, 1, lk),
                    (&gb[h * dh..], d, 1),
                    gemm::Parallelism::None,
                );
                // dP = dO_h v_h^T, then dS = P (dP - rowsum(dP P)) (the softmax backward).
                gemm_block(
                    &mut ds,
                    lk,
                    false,
                    1.0,
                    lq,
                    lk,
                    dh,
                    (&gb[h * dh..], d, 1),
                    (&vb[h * dh..], 1, d),
                    gemm::Parallelism::None,
                );
                for (dsr, pr) in ds.chunks_exact_mut(lk).zip(ph.chunks_exact(lk)) {
                    let dot: f32 = dsr.iter().zip(pr).map(|(a, b)| a * b).sum();
                    dsr.iter_mut().zip(pr).for_each(|(x, &pv)| *x = pv * (*x - dot));
                }
                // dQ_h = scale dS k_h; dK_h = scale dS^T q_h
                gemm_block(
                    &mut dq[h * dh..],
                    d,
                    false,
                    scale,
                    lq,
                    dh,
                    lk,
                    (&ds, lk, 1),
                    (&kb[h * dh..], d, 1),
                    gemm::Parallelism::None,
                );
                gemm_block(
                    &mut dk[h * dh..],
                    d,
                    false,
                    scale,
                    lk,
                    dh,
                    lq,
                    (&ds, 1, lk),
                    (&qb[h * dh..], d, 1),
                    gemm::Parallelism::None,
                );
            }
        });
    [dq, dk, dv]
}

#[derive(Debug, Clone)]
struct AttnState {
    q: FlexTensor,
    k: FlexTensor,
    v: FlexTensor,
    p: FlexTensor,
    dims: AttnDims,
}

#[derive(Debug)]
struct AttnBackward;

impl Backward<Flex, 3> for AttnBackward {
    type State = AttnState;

    fn backward(self, ops: Ops<AttnState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = dense(grads.consume::<Flex>(&ops.node));
        let st = ops.state;
        let s = st.dims;
        let out =
            attention_backward(f32s(&st.q), f32s(&st.k), f32s(&st.v), f32s(&st.p), f32s(&g), s);
        let [dq, dk, dv] = out;
        let out = [
            tensor(dq, &[s.b, s.lq, s.d()]),
            tensor(dk, &[s.b, s.lk, s.d()]),
            tensor(dv, &[s.b, s.lk, s.d()]),
        ];
        register(ops.parents.map(|p| p.map(|n| n.id)), out.map(Some), grads);
    }
}

/// Multi-head scaled dot-product attention on projected `q [B, Lq, D]`, `k, v [B, Lk, D]`
/// with `heads` heads as column blocks of D: softmax(q_h k_h^T / sqrt(D/heads)) v_h per head,
/// concatenated back to `[B, Lq, D]`. On flex it is one op (per sequence and head: two gemms
/// forward, four backward, the softmax in between), with no head transposes.
pub fn attention(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize) -> Tensor<3> {
    let [b, lq, d] = q.dims();
    let lk = k.dims()[1];
    assert_eq!(d % heads, 0, "attention: width {d} is not a multiple of {heads} heads");
    assert_eq!(k.dims(), [b, lk, d], "attention: k shape");
    assert_eq!(v.dims(), [b, lk, d], "attention: v shape");
    let s = AttnDims { b, lq, lk, heads, dh: d / heads };
    match on(&[kind_of(&q), kind_of(&k), kind_of(&v)]) {
        On::Flex => {
            let [q, k, v] = [q, k, v].map(flex);
            let (ctx, _) = attention_forward(f32s(&q), f32s(&k), f32s(&v), s);
            Tensor::from_primitive::<Flex>(tensor(ctx, &[b, lq, d]))
        }
        On::AutodiffFlex => {
            let [q, k, v] = [q, k, v].map(tracked);
            let (qd, kd, vd) = (
                dense(q.primitive().clone()),
                dense(k.primitive().clone()),
                dense(v.primitive().clone()),
            );
            let (ctx, p) = attention_forward(f32s(&qd), f32s(&kd), f32s(&vd), s);
            let y = tensor(ctx, &[b, lq, d]);
            let out = match AttnBackward
                .prepare::<NoCheckpointing>([q.node(), k.node(), v.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => {
                    let p = tensor(p, &[b * heads, lq, lk]);
                    prep.finish(AttnState { q: qd, k: kd, v: vd, p, dims: s }, y)
                }
                OpsKind::UnTracked(prep) => prep.finish(y),
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        On::Other => attention_reference(q, k, v, heads),
    }
}

/// The same attention from burn's ops (heads split into a batch dimension).
fn attention_reference(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, heads: usize) -> Tensor<3> {
    let [b, lq, d] = q.dims();
    let lk = k.dims()[1];
    let dh = d / heads;
    let split = |x: Tensor<3>, l: usize| x.reshape([b, l, heads, dh]).swap_dims(1, 2);
    let att = activation::softmax(
        split(q, lq).matmul(split(k, lk).swap_dims(2, 3)) / (dh as f64).sqrt(),
        3,
    );
    att.matmul(split(v, lk)).swap_dims(1, 2).reshape([b, lq, d])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::test_util::close;
    use burn::tensor::{Device, TensorData};

    /// Fused attention against burn's ops: context and the gradients of q, k and v, for
    /// self-attention and for a one-token query (cross-attention).
    #[test]
    fn fused_attention_matches_burn() {
        let device = Device::flex().autodiff();
        for (lq, lk) in [(7, 7), (1, 9)] {
            let (b, d, heads) = (3, 16, 4);
            let mk = |n: usize, seed: usize| {
                let v: Vec<f32> =
                    (0..n).map(|i| (((i + seed) * 7919 % 211) as f32 - 105.0) * 0.03).collect();
                v
            };
            let run = |fused: bool| {
                let q =
                    Tensor::<3>::from_data(TensorData::new(mk(b * lq * d, 1), [b, lq, d]), &device)
                        .require_grad();
                let k =
                    Tensor::<3>::from_data(TensorData::new(mk(b * lk * d, 2), [b, lk, d]), &device)
                        .require_grad();
                let v =
                    Tensor::<3>::from_data(TensorData::new(mk(b * lk * d, 3), [b, lk, d]), &device)
                        .require_grad();
                let y = if fused {
                    attention(q.clone(), k.clone(), v.clone(), heads)
                } else {
                    attention_reference(q.clone(), k.clone(), v.clone(), heads)
                };
                let wts = Tensor::<3>::from_data(
                    TensorData::new(
                        (0..b * lq * d).map(|i| (i % 11) as f32 - 5.0).collect::<Vec<f32>>(),
                        [b, lq, d],
                    ),
                    &device,
                );
                let g = (y.clone() * wts).sum().backward();
                let grads = [&q, &k, &v]
                    .map(|t| t.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap());
                (y.into_data().try_to_vec::<f32>().unwrap(), grads)
            };
            let (a, r) = (run(true), run(false));
            close(&a.0, &r.0, 1e-5, "context");
            for (i, name) in ["dq", "dk", "dv"].iter().enumerate() {
                close(&a.1[i], &r.1[i], 1e-4, name);
            }
        }
    }
}
