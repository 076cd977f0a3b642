//! The masked GRU's scan over a sequence as one op, with back-propagation through time
//! written out (the state projection's gemm per step, the gates element-wise).
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::Linear;
use burn::tensor::Tensor;

use super::{On, dense, f32s, flex, gemm_into, kind_of, on, register, tensor, tracked};
use crate::kernels;

/// What the GRU's backward needs, per step `[T * B, H]` each: the masked previous state, the
/// gates r, z, the candidate n and the state projection's candidate part W_hn h + b_hn.
#[derive(Debug, Clone)]
struct GruState {
    hp: Vec<f32>,
    r: Vec<f32>,
    z: Vec<f32>,
    n: Vec<f32>,
    ghn: Vec<f32>,
    w: FlexTensor,
    keep: Vec<f32>,
    t: usize,
    b: usize,
    h: usize,
}

/// The masked GRU over a sequence (PyTorch's gate layout r, z, n): for each step,
/// `hp = keep * h`, `[ar, az, an'] = gx + hp W + b`, `r, z = sigmoid`, `n = tanh(gx_n + r an')`,
/// `h = n + z (hp - n)`. Returns every state `[T * B, H]` and what the backward needs.
#[allow(clippy::too_many_arguments)] // The op's operands and sizes, as its backward keeps them.
fn gru_forward(
    gx: &[f32],
    h0: &[f32],
    wt: &FlexTensor,
    bias: &[f32],
    keep: &[f32],
    t: usize,
    b: usize,
    h: usize,
) -> (Vec<f32>, GruState) {
    let w = f32s(wt);
    let g = 3 * h;
    let mut out = vec![0.0; t * b * h];
    let mut st = GruState {
        hp: vec![0.0; t * b * h],
        r: vec![0.0; t * b * h],
        z: vec![0.0; t * b * h],
        n: vec![0.0; t * b * h],
        ghn: vec![0.0; t * b * h],
        w: wt.clone(),
        keep: keep.to_vec(),
        t,
        b,
        h,
    };
    let mut gh = vec![0.0; b * g];
    for s in 0..t {
        let rows = s * b * h..(s + 1) * b * h;
        // hp = keep * previous state
        {
            let prev: &[f32] = if s == 0 { h0 } else { &out[(s - 1) * b * h..s * b * h] };
            let hp = &mut st.hp[rows.clone()];
            for (i, (dst, src)) in hp.chunks_exact_mut(h).zip(prev.chunks_exact(h)).enumerate() {
                let k = keep[s * b + i];
                dst.iter_mut().zip(src).for_each(|(d, &x)| *d = k * x);
            }
        }
        for row in gh.chunks_exact_mut(g) {
            row.copy_from_slice(bias);
        }
        gemm_into(&mut gh, true, b, g, h, &st.hp[rows.clone()], h, 1, w, g, 1);
        for i in 0..b {
            let gxr = &gx[(s * b + i) * g..(s * b + i + 1) * g];
            let ghr = &gh[i * g..(i + 1) * g];
            let o = (s * b + i) * h;
            for j in 0..h {
                let r = 1.0 / (1.0 + kernels::exp(-(gxr[j] + ghr[j])));
                let z = 1.0 / (1.0 + kernels::exp(-(gxr[h + j] + ghr[h + j])));
                let a = gxr[2 * h + j] + r * ghr[2 * h + j];
                let e = kernels::exp(-2.0 * a.abs());
                let n = ((1.0 - e) / (1.0 + e)).copysign(a);
                let hp = st.hp[o + j];
                out[o + j] = n + z * (hp - n);
                st.r[o + j] = r;
                st.z[o + j] = z;
                st.n[o + j] = n;
                st.ghn[o + j] = ghr[2 * h + j];
            }
        }
    }
    (out, st)
}

impl GruState {
    /// Back-propagation through time from the outputs' gradient `dout [T * B, H]`: the
    /// gradients of gx `[T * B, 3H]`, h0 `[B, H]`, W `[H, 3H]` and the bias `[3H]`.
    fn grads(&self, dout: &[f32]) -> [Vec<f32>; 4] {
        let (t, b, h) = (self.t, self.b, self.h);
        let g = 3 * h;
        let w = f32s(&self.w);
        let mut dgx = vec![0.0; t * b * g];
        let mut dw = vec![0.0; h * g];
        let mut db = vec![0.0; g];
        let mut carry = vec![0.0; b * h]; // dL/dh_s from later steps
        let mut dhp = vec![0.0; b * h];
        for s in (0..t).rev() {
            let dg = &mut dgx[s * b * g..(s + 1) * b * g];
            for i in 0..b {
                let o = (s * b + i) * h;
                for j in 0..h {
                    let dh = dout[o + j] + carry[i * h + j];
                    let (r, z, n, hp) =
                        (self.r[o + j], self.z[o + j], self.n[o + j], self.hp[o + j]);
                    let dan = dh * (1.0 - z) * (1.0 - n * n);
                    let daz = dh * (hp - n) * z * (1.0 - z);
                    let dar = dan * self.ghn[o + j] * r * (1.0 - r);
                    dhp[i * h + j] = dh * z;
                    // Gate pre-activation gradients: gx gets (ar, az, an); the state
                    // projection gets (ar, az, r an) since an = gx_n + r (W_n hp + b_n).
                    dg[i * g + j] = dar;
                    dg[i * g + h + j] = daz;
                    dg[i * g + 2 * h + j] = dan;
                }
            }
            // dGh = dg with its candidate block scaled by r.
            let mut dgh = dg.to_vec();
            for i in 0..b {
                let o = (s * b + i) * h;
                for j in 0..h {
                    dgh[i * g + 2 * h + j] *= self.r[o + j];
                }
            }
            // dhp += dGh W^T; dW += hp^T dGh; db += colsum(dGh)
            gemm_into(&mut dhp, true, b, h, g, &dgh, g, 1, w, 1, g);
            gemm_into(
                &mut dw,
                true,
                h,
                g,
                b,
                &self.hp[s * b * h..(s + 1) * b * h],
                1,
                h,
                &dgh,
                g,
                1,
            );
            for row in dgh.chunks_exact(g) {
                db.iter_mut().zip(row).for_each(|(d, &x)| *d += x);
            }
            // Through the mask to the previous state.
            for i in 0..b {
                let k = self.keep[s * b + i];
                for j in 0..h {
                    carry[i * h + j] = k * dhp[i * h + j];
                }
            }
        }
        [dgx, carry, dw, db]
    }
}

#[derive(Debug)]
struct GruBackward;

impl Backward<Flex, 4> for GruBackward {
    type State = std::sync::Arc<GruState>;

    fn backward(self, ops: Ops<Self::State, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dout = dense(grads.consume::<Flex>(&ops.node));
        let st = ops.state;
        let (t, b, h) = (st.t, st.b, st.h);
        let out = st.grads(f32s(&dout));
        let [dgx, dh0, dw, db] = out;
        let out = [
            tensor(dgx, &[t * b, 3 * h]),
            tensor(dh0, &[b, h]),
            tensor(dw, &[h, 3 * h]),
            tensor(db, &[3 * h]),
        ];
        register(ops.parents.map(|p| p.map(|n| n.id)), out.map(Some), grads);
    }
}

/// The masked GRU's scan over `t` steps as one op on flex: `gx [T * B, 3H]` (the input
/// projection, row `s * B + b`), `h0 [B, H]`, the state projection `wh` (weight `[H, 3H]`
/// and bias) and `keep [T * B]` (0 where an episode starts: the state is zeroed before that
/// step). Returns every state `[T * B, H]`, or `None` off flex (the caller then runs its
/// step loop, which is the reference for this op).
pub fn gru_scan(
    gx: Tensor<2>,
    h0: Tensor<2>,
    wh: &Linear,
    keep: &Tensor<1>,
    t: usize,
) -> Option<Tensor<2>> {
    let [n, g] = gx.dims();
    let h = g / 3;
    let b = n / t;
    assert_eq!(h0.dims(), [b, h], "gru: h0 shape");
    let w = wh.weight.val();
    let bias = wh.bias.as_ref().map(|b| b.val())?;
    let place = on(&[kind_of(&gx), kind_of(&h0), kind_of(&w), kind_of(&bias)]);
    if matches!(place, On::Other) {
        return None;
    }
    // Read back only on flex (on a GPU this would be a blocking copy per forward).
    let keep = keep.clone().into_data().try_to_vec::<f32>().ok()?;
    assert_eq!(keep.len(), n, "gru: keep length");
    match place {
        On::Flex => {
            let [gx, h0, w] = [gx, h0, w].map(flex);
            let bias = flex(bias);
            let (out, _) = gru_forward(f32s(&gx), f32s(&h0), &w, f32s(&bias), &keep, t, b, h);
            Some(Tensor::from_primitive::<Flex>(tensor(out, &[n, h])))
        }
        On::AutodiffFlex => {
            let [gx, h0, w] = [gx, h0, w].map(tracked);
            let bias = tracked(bias);
            let wd = dense(w.primitive().clone());
            let (out, st) = gru_forward(
                f32s(&dense(gx.primitive().clone())),
                f32s(&dense(h0.primitive().clone())),
                &wd,
                f32s(&dense(bias.primitive().clone())),
                &keep,
                t,
                b,
                h,
            );
            let y = tensor(out, &[n, h]);
            let out = match GruBackward
                .prepare::<NoCheckpointing>([gx.node(), h0.node(), w.node(), bias.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => prep.finish(std::sync::Arc::new(st), y),
                OpsKind::UnTracked(prep) => prep.finish(y),
            };
            Some(Tensor::from_primitive::<Autodiff<Flex>>(out))
        }
        On::Other => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::test_util::close;
    use burn::tensor::{Device, TensorData};

    /// The fused GRU scan against the step loop over burn's ops: every state and the
    /// gradients of gx, h0 and the state projection, with an episode reset mid-sequence.
    #[test]
    fn fused_gru_matches_the_step_loop() {
        use crate::psnet::MaskedGru;
        let device = Device::flex().autodiff();
        let (t, b, hd) = (5, 3, 6);
        let gru = MaskedGru::new(4, hd, &device);
        let gxv: Vec<f32> =
            (0..t * b * 3 * hd).map(|i| ((i * 7919 % 97) as f32 - 48.0) * 0.04).collect();
        let h0v: Vec<f32> = (0..b * hd).map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.1).collect();
        // Env 1 starts an episode at step 2.
        let keep: Vec<f32> = (0..t * b).map(|i| if i == 2 * b + 1 { 0.0 } else { 1.0 }).collect();
        let run = |fused: bool| {
            let gx = Tensor::<2>::from_data(TensorData::new(gxv.clone(), [t * b, 3 * hd]), &device)
                .require_grad();
            let h0 = Tensor::<2>::from_data(TensorData::new(h0v.clone(), [b, hd]), &device)
                .require_grad();
            let k = Tensor::<1>::from_data(TensorData::new(keep.clone(), [t * b]), &device);
            let out = if fused {
                gru_scan(gx.clone(), h0.clone(), &gru.wh, &k, t).expect("on flex")
            } else {
                gru.scan_reference(gx.clone(), h0.clone(), k, t).0
            };
            let wts = Tensor::<2>::from_data(
                TensorData::new(
                    (0..t * b * hd).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(),
                    [t * b, hd],
                ),
                &device,
            );
            let g = (out.clone() * wts).sum().backward();
            let v = |x: Tensor<2>| x.into_data().try_to_vec::<f32>().unwrap();
            let grads = [
                v(gx.grad(&g).unwrap()),
                v(h0.grad(&g).unwrap()),
                v(gru.wh.weight.grad(&g).unwrap()),
                gru.wh
                    .bias
                    .as_ref()
                    .unwrap()
                    .grad(&g)
                    .unwrap()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap(),
            ];
            (v(out), grads)
        };
        let (a, r) = (run(true), run(false));
        close(&a.0, &r.0, 1e-5, "states");
        for (i, name) in ["dgx", "dh0", "dW", "db"].iter().enumerate() {
            close(&a.1[i], &r.1[i], 1e-4, name);
        }
    }
}
