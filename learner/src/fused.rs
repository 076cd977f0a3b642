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
use burn::nn::{LayerNorm, Linear};
use burn::tensor::{activation, Bytes, DType, Shape, Tensor};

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
            return g.par_chunks_mut(PAR_CHUNK).zip(y.par_chunks(PAR_CHUNK)).for_each(|(g, y)| self.backward(y, g));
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
    match kind_of(&x) {
        On::Flex => {
            let t = x.try_into_primitive::<Flex>().expect("a flex tensor");
            Tensor::from_primitive::<Flex>(map_flex(t, |s| act.forward(s)))
        }
        On::AutodiffFlex => {
            let t = x.try_into_primitive::<Autodiff<Flex>>().expect("an autodiff flex tensor");
            let out = match ActBackward(act).prepare::<NoCheckpointing>([t.node()]).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let y = map_flex(t.into_primitive(), |s| act.forward(s));
                    prep.finish(y.clone(), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(map_flex(t.into_primitive(), |s| act.forward(s))),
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
    // Threads pay off from about a million multiply-adds (flex's own threshold is 192^3).
    let par = if m * n * k >= 1 << 20 { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
    gemm_block(dst, n, accumulate, 1.0, m, n, k, (a, a_rs, a_cs), (b, b_rs, b_cs), par);
}

/// `dst [m, n] (+)= scale a [m, k] b [k, n]` where `dst` has row stride `d_rs` (a block of a
/// wider matrix) and `a`, `b` are `(data, row stride, col stride)`.
#[allow(clippy::too_many_arguments)]
fn gemm_block(dst: &mut [f32], d_rs: usize, accumulate: bool, scale: f32, m: usize, n: usize, k: usize, a: (&[f32], usize, usize), b: (&[f32], usize, usize), par: gemm::Parallelism) {
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * d_rs + n <= dst.len(), "gemm: output out of bounds");
    assert!(k == 0 || (m - 1) * a.1 + (k - 1) * a.2 < a.0.len(), "gemm: lhs out of bounds");
    assert!(k == 0 || (k - 1) * b.1 + (n - 1) * b.2 < b.0.len(), "gemm: rhs out of bounds");
    // SAFETY: the asserts above keep every index gemm forms inside the three slices.
    unsafe {
        gemm::gemm(
            m, n, k,
            dst.as_mut_ptr(), 1, d_rs as isize,
            accumulate,
            a.0.as_ptr(), a.2 as isize, a.1 as isize,
            b.0.as_ptr(), b.2 as isize, b.1 as isize,
            if accumulate { 1.0 } else { 0.0 }, scale,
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
    ctx.par_chunks_mut(lq * d).zip(p.par_chunks_mut(s.heads * lq * lk)).enumerate().for_each(|(bi, (ctx, p))| {
        let (qb, kb, vb) = (&q[bi * lq * d..(bi + 1) * lq * d], &k[bi * lk * d..(bi + 1) * lk * d], &v[bi * lk * d..(bi + 1) * lk * d]);
        for h in 0..s.heads {
            let ph = &mut p[h * lq * lk..(h + 1) * lq * lk];
            // S = scale q_h k_h^T
            gemm_block(ph, lk, false, scale, lq, lk, dh, (&qb[h * dh..], d, 1), (&kb[h * dh..], 1, d), gemm::Parallelism::None);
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
            gemm_block(&mut ctx[h * dh..], d, false, 1.0, lq, dh, lk, (ph, lk, 1), (&vb[h * dh..], d, 1), gemm::Parallelism::None);
        }
    });
    (ctx, p)
}

/// The gradients of q, k and v from the context's gradient `g [b, lq, d]`.
fn attention_backward(q: &[f32], k: &[f32], v: &[f32], p: &[f32], g: &[f32], s: AttnDims) -> [Vec<f32>; 3] {
    use rayon::prelude::*;
    let (d, dh, lq, lk) = (s.d(), s.dh, s.lq, s.lk);
    let scale = 1.0 / (dh as f32).sqrt();
    let mut dq = vec![0.0; s.b * lq * d];
    let mut dk = vec![0.0; s.b * lk * d];
    let mut dv = vec![0.0; s.b * lk * d];
    dq.par_chunks_mut(lq * d).zip(dk.par_chunks_mut(lk * d)).zip(dv.par_chunks_mut(lk * d)).enumerate().for_each(|(bi, ((dq, dk), dv))| {
        let (qb, kb, vb, gb) = (&q[bi * lq * d..(bi + 1) * lq * d], &k[bi * lk * d..(bi + 1) * lk * d], &v[bi * lk * d..(bi + 1) * lk * d], &g[bi * lq * d..(bi + 1) * lq * d]);
        let mut ds = vec![0.0; lq * lk];
        for h in 0..s.heads {
            let ph = &p[(bi * s.heads + h) * lq * lk..(bi * s.heads + h + 1) * lq * lk];
            // dV_h = P^T dO_h
            gemm_block(&mut dv[h * dh..], d, false, 1.0, lk, dh, lq, (ph, 1, lk), (&gb[h * dh..], d, 1), gemm::Parallelism::None);
            // dP = dO_h v_h^T, then dS = P (dP - rowsum(dP P)) (the softmax backward).
            gemm_block(&mut ds, lk, false, 1.0, lq, lk, dh, (&gb[h * dh..], d, 1), (&vb[h * dh..], 1, d), gemm::Parallelism::None);
            for (dsr, pr) in ds.chunks_exact_mut(lk).zip(ph.chunks_exact(lk)) {
                let dot: f32 = dsr.iter().zip(pr).map(|(a, b)| a * b).sum();
                dsr.iter_mut().zip(pr).for_each(|(x, &pv)| *x = pv * (*x - dot));
            }
            // dQ_h = scale dS k_h; dK_h = scale dS^T q_h
            gemm_block(&mut dq[h * dh..], d, false, scale, lq, dh, lk, (&ds, lk, 1), (&kb[h * dh..], d, 1), gemm::Parallelism::None);
            gemm_block(&mut dk[h * dh..], d, false, scale, lk, dh, lq, (&ds, 1, lk), (&qb[h * dh..], d, 1), gemm::Parallelism::None);
        }
    });
    [dq, dk, dv]
}

fn tensor_3d(v: Vec<f32>, dims: [usize; 3]) -> FlexTensor {
    FlexTensor::new(Bytes::from_elems(v), Layout::contiguous(Shape::from(dims.to_vec())), DType::F32)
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
        let out = attention_backward(f32s(&st.q), f32s(&st.k), f32s(&st.v), f32s(&st.p), f32s(&g), s);
        let shapes = [[s.b, s.lq, s.d()], [s.b, s.lk, s.d()], [s.b, s.lk, s.d()]];
        for ((parent, grad), dims) in ops.parents.into_iter().zip(out).zip(shapes) {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, tensor_3d(grad, dims));
            }
        }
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
            let [q, k, v] = [q, k, v].map(|t| dense(t.try_into_primitive::<Flex>().expect("flex")));
            let (ctx, _) = attention_forward(f32s(&q), f32s(&k), f32s(&v), s);
            Tensor::from_primitive::<Flex>(tensor_3d(ctx, [b, lq, d]))
        }
        On::AutodiffFlex => {
            let [q, k, v] = [q, k, v].map(|t| t.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex"));
            let (qd, kd, vd) = (dense(q.primitive().clone()), dense(k.primitive().clone()), dense(v.primitive().clone()));
            let (ctx, p) = attention_forward(f32s(&qd), f32s(&kd), f32s(&vd), s);
            let y = tensor_3d(ctx, [b, lq, d]);
            let out = match AttnBackward.prepare::<NoCheckpointing>([q.node(), k.node(), v.node()]).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let p = tensor_3d(p, [b * heads, lq, lk]);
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
    let att = activation::softmax(split(q, lq).matmul(split(k, lk).swap_dims(2, 3)) / (dh as f64).sqrt(), 3);
    att.matmul(split(v, lk)).swap_dims(1, 2).reshape([b, lq, d])
}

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
fn gru_forward(gx: &[f32], h0: &[f32], w: &[f32], bias: &[f32], keep: &[f32], t: usize, b: usize, h: usize) -> (Vec<f32>, GruState) {
    let g = 3 * h;
    let mut out = vec![0.0; t * b * h];
    let mut st = GruState { hp: vec![0.0; t * b * h], r: vec![0.0; t * b * h], z: vec![0.0; t * b * h], n: vec![0.0; t * b * h], ghn: vec![0.0; t * b * h], w: FlexTensor::empty(Shape::from(vec![0]), DType::F32), keep: keep.to_vec(), t, b, h };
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
                    let (r, z, n, hp) = (self.r[o + j], self.z[o + j], self.n[o + j], self.hp[o + j]);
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
            gemm_into(&mut dw, true, h, g, b, &self.hp[s * b * h..(s + 1) * b * h], 1, h, &dgh, g, 1);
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
        let shapes: [Vec<usize>; 4] = [vec![t * b, 3 * h], vec![b, h], vec![h, 3 * h], vec![3 * h]];
        for ((parent, grad), dims) in ops.parents.into_iter().zip(out).zip(shapes) {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, FlexTensor::new(Bytes::from_elems(grad), Layout::contiguous(Shape::from(dims)), DType::F32));
            }
        }
    }
}

/// The masked GRU's scan over `t` steps as one op on flex: `gx [T * B, 3H]` (the input
/// projection, row `s * B + b`), `h0 [B, H]`, the state projection `wh` (weight `[H, 3H]`
/// and bias) and `keep [T * B]` (0 where an episode starts: the state is zeroed before that
/// step). Returns every state `[T * B, H]`, or `None` off flex (the caller then runs its
/// step loop, which is the reference for this op).
pub fn gru_scan(gx: Tensor<2>, h0: Tensor<2>, wh: &Linear, keep: &Tensor<1>, t: usize) -> Option<Tensor<2>> {
    let [n, g] = gx.dims();
    let h = g / 3;
    let b = n / t;
    assert_eq!(h0.dims(), [b, h], "gru: h0 shape");
    let w = wh.weight.val();
    let bias = wh.bias.as_ref().map(|b| b.val())?;
    let keep = keep.clone().into_data().try_to_vec::<f32>().ok()?;
    assert_eq!(keep.len(), n, "gru: keep length");
    match on(&[kind_of(&gx), kind_of(&h0), kind_of(&w), kind_of(&bias)]) {
        On::Flex => {
            let [gx, h0, w] = [gx, h0, w].map(|t| dense(t.try_into_primitive::<Flex>().expect("flex")));
            let bias = dense(bias.try_into_primitive::<Flex>().expect("flex"));
            let (out, _) = gru_forward(f32s(&gx), f32s(&h0), f32s(&w), f32s(&bias), &keep, t, b, h);
            Some(Tensor::from_primitive::<Flex>(tensor_2d(out, n, h)))
        }
        On::AutodiffFlex => {
            let [gx, h0, w] = [gx, h0, w].map(|t| t.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex"));
            let bias = bias.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
            let wd = dense(w.primitive().clone());
            let (out, mut st) = gru_forward(f32s(&dense(gx.primitive().clone())), f32s(&dense(h0.primitive().clone())), f32s(&wd), f32s(&dense(bias.primitive().clone())), &keep, t, b, h);
            let y = tensor_2d(out, n, h);
            let out = match GruBackward.prepare::<NoCheckpointing>([gx.node(), h0.node(), w.node(), bias.node()]).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    st.w = wd;
                    prep.finish(std::sync::Arc::new(st), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(y),
            };
            Some(Tensor::from_primitive::<Autodiff<Flex>>(out))
        }
        On::Other => None,
    }
}

/// The epsilon of every LayerNorm in the networks (burn's default), which the fused op, the
/// layers' configs and the ONNX exporter share.
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// Rows per rayon task in the row-wise ops.
const ROW_CHUNK: usize = 256;

/// LayerNorm over rows of width `d`: returns `y`, and the normalised `xhat` and `1/std` per
/// row for the backward.
fn layer_norm_forward(x: &[f32], gamma: &[f32], beta: Option<&[f32]>, d: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    use rayon::prelude::*;
    let rows = x.len() / d;
    let mut y = vec![0.0; x.len()];
    let mut xhat = vec![0.0; x.len()];
    let mut rstd = vec![0.0; rows];
    y.par_chunks_mut(ROW_CHUNK * d).zip(xhat.par_chunks_mut(ROW_CHUNK * d)).zip(rstd.par_chunks_mut(ROW_CHUNK)).zip(x.par_chunks(ROW_CHUNK * d)).for_each(|(((y, xh), rs), x)| {
        for (((y, xh), r), x) in y.chunks_exact_mut(d).zip(xh.chunks_exact_mut(d)).zip(rs.iter_mut()).zip(x.chunks_exact(d)) {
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
    shape: Shape,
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
                for (((dx, dy), xh), &r) in dx.chunks_exact_mut(d).zip(dy.chunks_exact(d)).zip(xh.chunks_exact(d)).zip(rs) {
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

fn register_ln(st: &LayerNormState, g: FlexTensor, parents: Vec<Option<burn::backend::autodiff::NodeId>>, grads: &mut Gradients) {
    let g = dense(g);
    let out = st.grads(f32s(&g));
    let shapes = [st.shape.clone(), Shape::from(vec![st.d]), Shape::from(vec![st.d])];
    for ((parent, grad), shape) in parents.into_iter().zip(out).zip(shapes) {
        if let Some(id) = parent {
            grads.register::<Flex>(id, FlexTensor::new(Bytes::from_elems(grad), Layout::contiguous(shape), DType::F32));
        }
    }
}

impl Backward<Flex, 3> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<LayerNormState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        register_ln(&ops.state, g, ops.parents.into_iter().map(|p| p.map(|n| n.id)).collect(), grads);
    }
}

impl Backward<Flex, 2> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<LayerNormState, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let g = grads.consume::<Flex>(&ops.node);
        register_ln(&ops.state, g, ops.parents.into_iter().map(|p| p.map(|n| n.id)).collect(), grads);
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
    let mut kinds = vec![kind_of(&x), kind_of(&gamma)];
    kinds.extend(beta.as_ref().map(kind_of));
    let shape = Shape::from(dims.to_vec());
    match on(&kinds) {
        On::Flex => {
            let x = dense(x.try_into_primitive::<Flex>().expect("flex"));
            let g = dense(gamma.try_into_primitive::<Flex>().expect("flex"));
            let b = beta.map(|b| dense(b.try_into_primitive::<Flex>().expect("flex")));
            let (y, _, _) = layer_norm_forward(f32s(&x), f32s(&g), b.as_ref().map(f32s), d);
            Tensor::from_primitive::<Flex>(FlexTensor::new(Bytes::from_elems(y), Layout::contiguous(shape), DType::F32))
        }
        On::AutodiffFlex => {
            let x = x.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
            let g = gamma.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex");
            let gd = dense(g.primitive().clone());
            let b = beta.map(|b| b.try_into_primitive::<Autodiff<Flex>>().expect("autodiff flex"));
            let bd = b.as_ref().map(|b| dense(b.primitive().clone()));
            let (y, xhat, rstd) = layer_norm_forward(f32s(&dense(x.primitive().clone())), f32s(&gd), bd.as_ref().map(f32s), d);
            let y = FlexTensor::new(Bytes::from_elems(y), Layout::contiguous(shape.clone()), DType::F32);
            let st = LayerNormState { xhat: std::sync::Arc::new(xhat), rstd: std::sync::Arc::new(rstd), gamma: gd, d, shape };
            let out = match b {
                Some(b) => match <LayerNormBackward as Backward<Flex, 3>>::prepare::<NoCheckpointing>(LayerNormBackward, [x.node(), g.node(), b.node()]).compute_bound().stateful() {
                    OpsKind::Tracked(prep) => prep.finish(st, y),
                    OpsKind::UnTracked(prep) => prep.finish(y),
                },
                None => match <LayerNormBackward as Backward<Flex, 2>>::prepare::<NoCheckpointing>(LayerNormBackward, [x.node(), g.node()]).compute_bound().stateful() {
                    OpsKind::Tracked(prep) => prep.finish(st, y),
                    OpsKind::UnTracked(prep) => prep.finish(y),
                },
            };
            Tensor::from_primitive::<Autodiff<Flex>>(out)
        }
        On::Other => norm.forward(x),
    }
}

/// Which backend a set of tensors is on, for the fused path.
enum On {
    Flex,
    AutodiffFlex,
    Other,
}

/// Where one tensor lives.
fn kind_of<const D: usize>(t: &Tensor<D>) -> On {
    if t.dtype() != DType::F32 {
        return On::Other;
    }
    match &t.clone().into_dispatch().kind {
        DispatchTensorKind::Flex(_) => On::Flex,
        DispatchTensorKind::Autodiff(inner) if matches!(**inner, DispatchTensorKind::Flex(_)) => On::AutodiffFlex,
        _ => On::Other,
    }
}

/// The common place of several tensors (`Other` when they differ).
fn on(kinds: &[On]) -> On {
    if kinds.iter().all(|k| matches!(k, On::Flex)) {
        On::Flex
    } else if kinds.iter().all(|k| matches!(k, On::AutodiffFlex)) {
        On::AutodiffFlex
    } else {
        On::Other
    }
}

fn linear_2d(x: Tensor<2>, w: Tensor<2>, b: Option<Tensor<1>>) -> Tensor<2> {
    let mut kinds = vec![kind_of(&x), kind_of(&w)];
    kinds.extend(b.as_ref().map(kind_of));
    match on(&kinds) {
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

    /// Fused attention against burn's ops: context and the gradients of q, k and v, for
    /// self-attention and for a one-token query (cross-attention).
    #[test]
    fn fused_attention_matches_burn() {
        let device = Device::default().autodiff();
        for (lq, lk) in [(7, 7), (1, 9)] {
            let (b, d, heads) = (3, 16, 4);
            let mk = |n: usize, seed: usize| {
                let v: Vec<f32> = (0..n).map(|i| (((i + seed) * 7919 % 211) as f32 - 105.0) * 0.03).collect();
                v
            };
            let run = |fused: bool| {
                let q = Tensor::<3>::from_data(TensorData::new(mk(b * lq * d, 1), [b, lq, d]), &device).require_grad();
                let k = Tensor::<3>::from_data(TensorData::new(mk(b * lk * d, 2), [b, lk, d]), &device).require_grad();
                let v = Tensor::<3>::from_data(TensorData::new(mk(b * lk * d, 3), [b, lk, d]), &device).require_grad();
                let y = if fused { attention(q.clone(), k.clone(), v.clone(), heads) } else { attention_reference(q.clone(), k.clone(), v.clone(), heads) };
                let wts = Tensor::<3>::from_data(TensorData::new((0..b * lq * d).map(|i| (i % 11) as f32 - 5.0).collect::<Vec<f32>>(), [b, lq, d]), &device);
                let g = (y.clone() * wts).sum().backward();
                let grads = [&q, &k, &v].map(|t| t.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap());
                (y.into_data().try_to_vec::<f32>().unwrap(), grads)
            };
            let (a, r) = (run(true), run(false));
            close(&a.0, &r.0, 1e-5, "context");
            for (i, name) in ["dq", "dk", "dv"].iter().enumerate() {
                close(&a.1[i], &r.1[i], 1e-4, name);
            }
        }
    }

    /// The fused GRU scan against the step loop over burn's ops: every state and the
    /// gradients of gx, h0 and the state projection, with an episode reset mid-sequence.
    #[test]
    fn fused_gru_matches_the_step_loop() {
        use crate::psnet::MaskedGru;
        let device = Device::default().autodiff();
        let (t, b, hd) = (5, 3, 6);
        let gru = MaskedGru::new(4, hd, &device);
        let gxv: Vec<f32> = (0..t * b * 3 * hd).map(|i| ((i * 7919 % 97) as f32 - 48.0) * 0.04).collect();
        let h0v: Vec<f32> = (0..b * hd).map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.1).collect();
        // Env 1 starts an episode at step 2.
        let keep: Vec<f32> = (0..t * b).map(|i| if i == 2 * b + 1 { 0.0 } else { 1.0 }).collect();
        let run = |fused: bool| {
            let gx = Tensor::<2>::from_data(TensorData::new(gxv.clone(), [t * b, 3 * hd]), &device).require_grad();
            let h0 = Tensor::<2>::from_data(TensorData::new(h0v.clone(), [b, hd]), &device).require_grad();
            let k = Tensor::<1>::from_data(TensorData::new(keep.clone(), [t * b]), &device);
            let out = if fused { gru_scan(gx.clone(), h0.clone(), &gru.wh, &k, t).expect("on flex") } else { gru.scan_reference(gx.clone(), h0.clone(), k, t).0 };
            let wts = Tensor::<2>::from_data(TensorData::new((0..t * b * hd).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), [t * b, hd]), &device);
            let g = (out.clone() * wts).sum().backward();
            let v = |x: Tensor<2>| x.into_data().try_to_vec::<f32>().unwrap();
            let grads = [v(gx.grad(&g).unwrap()), v(h0.grad(&g).unwrap()), v(gru.wh.weight.grad(&g).unwrap()), gru.wh.bias.as_ref().unwrap().grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap()];
            (v(out), grads)
        };
        let (a, r) = (run(true), run(false));
        close(&a.0, &r.0, 1e-5, "states");
        for (i, name) in ["dgx", "dh0", "dW", "db"].iter().enumerate() {
            close(&a.1[i], &r.1[i], 1e-4, name);
        }
    }

    /// The fused LayerNorm against burn's: output and the gradients of input, gamma and beta.
    #[test]
    fn fused_layer_norm_matches_burn() {
        use burn::nn::LayerNormConfig;
        let device = Device::default().autodiff();
        let mut norm = LayerNormConfig::new(16).with_epsilon(LAYER_NORM_EPS).init(&device);
        // Non-trivial gamma and beta (burn starts them at 1 and 0).
        norm.gamma = burn::module::Param::from_tensor(Tensor::from_data(TensorData::new((0..16).map(|i| 0.5 + i as f32 * 0.1).collect::<Vec<f32>>(), [16]), &device));
        norm.beta = Some(burn::module::Param::from_tensor(Tensor::from_data(TensorData::new((0..16).map(|i| i as f32 * 0.05 - 0.3).collect::<Vec<f32>>(), [16]), &device)));
        let vals: Vec<f32> = (0..5 * 3 * 16).map(|i| ((i * 7919 % 89) as f32 - 44.0) * 0.05).collect();
        let run = |fused: bool| {
            let x = Tensor::<3>::from_data(TensorData::new(vals.clone(), [5, 3, 16]), &device).require_grad();
            let y = if fused { layer_norm(&norm, x.clone()) } else { norm.forward(x.clone()) };
            let wts = Tensor::<3>::from_data(TensorData::new((0..5 * 3 * 16).map(|i| (i % 9) as f32 - 4.0).collect::<Vec<f32>>(), [5, 3, 16]), &device);
            let g = (y.clone() * wts).sum().backward();
            let v1 = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().unwrap();
            let grads = [x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap(), v1(norm.gamma.grad(&g).unwrap()), v1(norm.beta.as_ref().unwrap().grad(&g).unwrap())];
            (y.into_data().try_to_vec::<f32>().unwrap(), grads)
        };
        let (a, r) = (run(true), run(false));
        close(&a.0, &r.0, 1e-5, "y");
        for (i, name) in ["dx", "dgamma", "dbeta"].iter().enumerate() {
            close(&a.1[i], &r.1[i], 1e-4, name);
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
                let gx = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
                let gw = layer.weight.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
                let gb = layer.bias.as_ref().map(|b| b.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap());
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
            let plain = LinearConfig::new(24, 40).with_bias(bias).init(&Device::default());
            let x = Tensor::<2>::from_data(TensorData::new(vals[..24 * 7 * 2].to_vec(), [14, 24]), &Device::default());
            close(&linear(&plain, x.clone()).into_data().try_to_vec::<f32>().unwrap(), &plain.forward(x).into_data().try_to_vec::<f32>().unwrap(), 1e-5, "y without autodiff");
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
            let gx = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();

            let xr = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &device).require_grad();
            let yr = act.reference(xr.clone().swap_dims(0, 1)) * xr.clone().swap_dims(0, 1);
            let gr = yr.clone().sum().backward();
            let gxr = xr.grad(&gr).unwrap().into_data().try_to_vec::<f32>().unwrap();

            let (a, b) = (y.into_data().try_to_vec::<f32>().unwrap(), yr.into_data().try_to_vec::<f32>().unwrap());
            for i in 0..a.len() {
                assert!((a[i] - b[i]).abs() <= 2e-6 * b[i].abs().max(1.0), "{act:?} value {i}: {} vs {}", a[i], b[i]);
                assert!((gx[i] - gxr[i]).abs() <= 2e-5 * gxr[i].abs().max(1.0), "{act:?} grad {i}: {} vs {}", gx[i], gxr[i]);
            }
            // Without autodiff.
            let plain = Tensor::<2>::from_data(TensorData::new(vals.clone(), [20, 30]), &Device::default());
            let p = apply(act, plain.clone()).into_data().try_to_vec::<f32>().unwrap();
            let pr = act.reference(plain).into_data().try_to_vec::<f32>().unwrap();
            assert!(p.iter().zip(&pr).all(|(a, b)| (a - b).abs() <= 2e-6 * b.abs().max(1.0)), "{act:?} without autodiff");
        }
    }
}
