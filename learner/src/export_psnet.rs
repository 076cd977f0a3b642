//! ONNX export of PS-Net's deployable path: the standard-input encoder and the policy head,
//! one control step per call (opset 17, batch dimension symbolic).
//!
//! Inputs `obs [B, 450]` (o^H, oldest frame first), `depth [B, H, W]` (metres), `state_in
//! [B, G]` (the GRU state; the caller zeroes it at an episode start, exactly as the masked
//! GRU does in training). Outputs `actions [B, 12]`, `state_out [B, G]`, `v_hat [B, 3]`,
//! `log_std [12]`. Every op maps to `psnet`'s burn code: the patch convolutions (kernel =
//! stride) as Reshape, Transpose and MatMul, ELU (as max(x, exp(min(x, 0)) - 1)), MatMul/Add,
//! LayerNormalization, Softmax (rows padded to a multiple of 64 for tract's row kernels),
//! the last layer's feed-forward output taken after the token mean (it is affine), and the
//! GRU gates (Slice, Sigmoid, Tanh). The manifest sits in `metadata_props`. Measured with
//! `gallop bench inference --profile`, which prints where tract's time goes.
use crate::export::{self, Graph, int, names};
use crate::optim::host;
use crate::psnet::{Attention, Cnn, EncoderLayer, PsNet};
use burn::module::Module;
use burn::nn::Linear;
use gallop_proto::obs_spec::{FRAME_DIM, POLICY_OBS_DIM};
use gallop_proto::pb::Manifest;

/// Name of the depth input.
pub const DEPTH: &str = "depth";
/// Name of the velocity-estimate output.
pub const V_HAT: &str = "v_hat";
/// Name of the estimated surroundings latent z_hat_c (the Table I harness's collapse metric).
pub const Z_C: &str = "z_c";

impl Graph {
    /// A patch convolution (kernel = stride `k`) on a channel-last grid `[B, H, W, C]` ->
    /// `[B, H/k * W/k, C_out]`, as burn computes it: each patch flattened as (channel, row,
    /// column), then the Linear. One Reshape, Transpose and MatMul: faster in tract than a
    /// Conv, whose im2col is built for overlapping windows.
    fn patch_conv(&mut self, x: &str, pc: &crate::psnet::PatchConv, [h, w, c]: [i64; 3]) -> String {
        let k = pc.k as i64;
        let x = self.reshape(x, &[0, h / k, k, w / k, k, c]);
        let x = self.transpose(&x, &[0, 1, 3, 5, 2, 4]);
        let x = self.reshape(&x, &[0, (h / k) * (w / k), c * k * k]);
        self.linear(&x, &pc.proj)
    }

    /// `[B, H, W]` -> `[B, L, D]` tokens in row-major patch order.
    fn cnn(&mut self, img: &str, cnn: &Cnn, [h, w]: [i64; 2]) -> String {
        let x = self.patch_conv(img, &cnn.c1, [h, w, 1]);
        let x = self.elu(&x);
        let c1 = cnn.c1.proj.weight.val().dims()[1] as i64;
        let k1 = cnn.c1.k as i64;
        let x = self.patch_conv(&x, &cnn.c2, [h / k1, w / k1, c1]);
        self.elu(&x)
    }

    /// Self-attention of `x [B, L, D]` (query = key = value input). The q, k and v
    /// projections are one MatMul (`[D, 3D]`) and the 1/sqrt(d_head) score scale is folded
    /// into the q weights: the same function with fewer ops.
    fn attention(&mut self, x: &str, a: &Attention, l: i64, d: i64) -> String {
        let h = a.heads as i64;
        let dh = d / h;
        let du = d as usize;
        let scale = 1.0 / (dh as f32).sqrt();
        let (wq, wk, wv) = (host(a.q.weight.val()), host(a.k.weight.val()), host(a.v.weight.val()));
        let bias = |l: &Linear| l.bias.as_ref().map_or(vec![0.0; du], |b| host(b.val()));
        let (bq, bk, bv) = (bias(&a.q), bias(&a.k), bias(&a.v));
        // Row i of the fused weight is [wq[i] * scale, wk[i], wv[i]].
        let mut w = Vec::with_capacity(3 * du * du);
        for i in 0..du {
            w.extend(wq[i * du..(i + 1) * du].iter().map(|x| x * scale));
            w.extend_from_slice(&wk[i * du..(i + 1) * du]);
            w.extend_from_slice(&wv[i * du..(i + 1) * du]);
        }
        let b: Vec<f32> = bq.iter().map(|x| x * scale).chain(bk).chain(bv).collect();
        let wn = self.constant("w_qkv", &[du, 3 * du], &w);
        let bn = self.constant("b_qkv", &[3 * du], &b);
        let mm = self.op("MatMul", &[x, &wn], vec![]);
        let qkv = self.op("Add", &[&mm, &bn], vec![]);
        let heads = |g: &mut Graph, i: i64, perm: &[i64]| {
            let y = g.slice(&qkv, 2, i * d, (i + 1) * d);
            let y = g.reshape(&y, &[0, l, h, dh]);
            g.transpose(&y, perm)
        };
        let q = heads(self, 0, &[0, 2, 1, 3]);
        let k = heads(self, 1, &[0, 2, 3, 1]);
        let v = heads(self, 2, &[0, 2, 1, 3]);
        let s = self.op("MatMul", &[&q, &k], vec![]);
        let att = self.softmax_rows(&s, l);
        let ctx = self.op("MatMul", &[&att, &v], vec![]);
        let ctx = self.transpose(&ctx, &[0, 2, 1, 3]);
        let ctx = self.reshape(&ctx, &[0, l, d]);
        self.linear(&ctx, &a.o)
    }

    /// Softmax over the last axis (length `l`) of a rank-4 tensor. tract's f32 Softmax runs
    /// three vector kernels per row, 64 lanes wide, through a scratch copy unless the row is
    /// a whole number of 64-lane blocks; so the rows are padded with -inf (weight exactly 0)
    /// to the next multiple of 64 and sliced back, which is faster (`bench inference --profile`).
    fn softmax_rows(&mut self, s: &str, l: i64) -> String {
        let pad = (64 - l % 64) % 64;
        if pad == 0 {
            return self.op("Softmax", &[s], vec![int("axis", -1)]);
        }
        let pads = self.int64s("pads", &[0, 0, 0, 0, 0, 0, 0, pad]);
        let fill = self.constant("neg_inf", &[], &[f32::NEG_INFINITY]);
        let padded = self.op("Pad", &[s, &pads, &fill], vec![]);
        let att = self.op("Softmax", &[&padded], vec![int("axis", -1)]);
        self.slice(&att, 3, 0, l)
    }

    /// One pre-norm layer up to the feed-forward's hidden activation: `(x + attention, elu(ff1))`.
    fn encoder_layer_hidden(
        &mut self,
        x: &str,
        e: &EncoderLayer,
        l: i64,
        d: i64,
    ) -> (String, String) {
        let n = self.layer_norm(x, &e.norm1);
        let a = self.attention(&n, &e.attn, l, d);
        let x = self.op("Add", &[x, &a], vec![]);
        let n = self.layer_norm(&x, &e.norm2);
        let f = self.linear(&n, &e.ff1);
        (x, self.elu(&f))
    }

    fn encoder_layer(&mut self, x: &str, e: &EncoderLayer, l: i64, d: i64) -> String {
        let (x, f) = self.encoder_layer_hidden(x, e, l, d);
        let f = self.linear(&f, &e.ff2);
        self.op("Add", &[&x, &f], vec![])
    }

    /// The last layer, read out as the GRU reads it: `[B, 2D]` = [token 0's output, the mean
    /// of the other tokens' outputs]. ff2 is affine, so the mean of its outputs is ff2 of the
    /// mean of its inputs: ff2 runs on two rows instead of `l` (the same function, fewer
    /// FLOPs).
    fn encoder_readout(&mut self, x: &str, e: &EncoderLayer, l: i64, d: i64) -> String {
        let (x, f) = self.encoder_layer_hidden(x, e, l, d);
        let ff = e.ff1.weight.val().dims()[1] as i64;
        let first = |g: &mut Graph, t: &str, w: i64| {
            let y = g.slice(t, 1, 0, 1);
            g.reshape(&y, &[0, w])
        };
        let rest = |g: &mut Graph, t: &str| {
            let y = g.slice(t, 1, 1, l);
            g.mean(&y, 1, false)
        };
        let (x0, f0) = (first(self, &x, d), first(self, &f, ff));
        let (xm, fm) = (rest(self, &x), rest(self, &f));
        let f0 = self.linear(&f0, &e.ff2);
        let fm = self.linear(&fm, &e.ff2);
        let y0 = self.op("Add", &[&x0, &f0], vec![]);
        let ym = self.op("Add", &[&xm, &fm], vec![]);
        self.op("Concat", &[&y0, &ym], vec![int("axis", 1)])
    }
}

/// Serialises PS-Net's deployable path with `manifest`.
pub fn export_psnet_onnx(net: &PsNet, manifest: &Manifest) -> Vec<u8> {
    let net = net.valid();
    let [h, w, _s, _k, z, zf, zc, gru] = net.sizes;
    let enc = &net.encoder;
    let d = enc.pos.val().dims()[2] as i64;
    let l = ((h / 8) * (w / 8)) as i64;
    let mut g = Graph::new();
    // Tokens: the proprio token, then the depth tokens, plus the position embedding.
    let p = g.mlp(names::OBS, &enc.proprio);
    let axes = g.int64s("axes", &[1]);
    let p = g.op("Unsqueeze", &[&p, &axes], vec![]);
    let dt = g.cnn(DEPTH, &enc.depth, [h as i64, w as i64]);
    let tokens = g.op("Concat", &[&p, &dt], vec![int("axis", 1)]);
    let pos = enc.pos.val();
    let pos = g.constant("pos", &pos.dims(), &host(pos));
    let mut x = g.op("Add", &[&tokens, &pos], vec![]);
    let (last, inner) = enc.layers.split_last().expect("the encoder has a layer");
    for layer in inner {
        x = g.encoder_layer(&x, layer, l + 1, d);
    }
    let gin = g.encoder_readout(&x, last, l + 1, d);
    // GRU step (gates reset, update, new): h' = n + z (h - n).
    let hd = gru as i64;
    let gx = g.linear(&gin, &enc.gru.wx);
    let gh = g.linear(names::STATE_IN, &enc.gru.wh);
    let part = |g: &mut Graph, t: &str, i: i64| g.slice(t, 1, i * hd, (i + 1) * hd);
    let (xr, hr) = (part(&mut g, &gx, 0), part(&mut g, &gh, 0));
    let r = g.op("Add", &[&xr, &hr], vec![]);
    let r = g.op("Sigmoid", &[&r], vec![]);
    let (xz, hz) = (part(&mut g, &gx, 1), part(&mut g, &gh, 1));
    let zg = g.op("Add", &[&xz, &hz], vec![]);
    let zg = g.op("Sigmoid", &[&zg], vec![]);
    let (xn, hn) = (part(&mut g, &gx, 2), part(&mut g, &gh, 2));
    let rn = g.op("Mul", &[&r, &hn], vec![]);
    let n = g.op("Add", &[&xn, &rn], vec![]);
    let n = g.op("Tanh", &[&n], vec![]);
    let hmn = g.op("Sub", &[names::STATE_IN, &n], vec![]);
    let zh = g.op("Mul", &[&zg, &hmn], vec![]);
    g.op_to("Add", &[&n, &zh], names::STATE_OUT);
    // Heads: [v (3), z mean, z log-variance, z_f, z_c]; the policy reads the mean.
    let y = g.linear(names::STATE_OUT, &enc.head);
    let (z, zf, zc) = (z as i64, zf as i64, zc as i64);
    let v = g.slice(&y, 1, 0, 3);
    g.op_to("Identity", &[&v], V_HAT);
    let z_mu = g.slice(&y, 1, 3, 3 + z);
    let rest = g.slice(&y, 1, 3 + 2 * z, 3 + 2 * z + zf + zc);
    let z_c = g.slice(&y, 1, 3 + 2 * z + zf, 3 + 2 * z + zf + zc);
    g.op_to("Identity", &[&z_c], Z_C);
    let frame = g.slice(names::OBS, 1, (POLICY_OBS_DIM - FRAME_DIM) as i64, POLICY_OBS_DIM as i64);
    let pin = g.op("Concat", &[&frame, V_HAT, &z_mu, &rest], vec![int("axis", 1)]);
    let a = g.mlp(&pin, &net.policy);
    g.op_to("Identity", &[&a], names::ACTIONS);
    let ls = host(net.log_std.val());
    let lsn = g.constant("log_std_value", &[ls.len()], &ls);
    g.op_to("Identity", &[&lsn], names::LOG_STD);
    let inputs = vec![
        export::value_info(names::OBS, &[None, Some(POLICY_OBS_DIM)]),
        export::value_info(DEPTH, &[None, Some(h), Some(w)]),
        export::value_info(names::STATE_IN, &[None, Some(gru)]),
    ];
    let outputs = vec![
        export::value_info(names::ACTIONS, &[None, Some(ls.len())]),
        export::value_info(names::STATE_OUT, &[None, Some(gru)]),
        export::value_info(V_HAT, &[None, Some(3)]),
        export::value_info(Z_C, &[None, Some(zc as usize)]),
        export::value_info(names::LOG_STD, &[Some(ls.len())]),
    ];
    export::model_bytes(g.nodes, g.inits, inputs, outputs, manifest)
}
