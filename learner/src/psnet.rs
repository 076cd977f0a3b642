//! PS-Net, MOVE's pseudo-siamese network (DESIGN §1), and its auxiliary losses.
//!
//! Shapes: N = T x B transitions laid out `t * B + b` (the storage's batch layout), o^H the
//! 450-d proprioception history, d the front depth image `[H, W]`, s_t the 48-d privileged
//! state, m_t the cube map `[5, S, S]` and the foot depth `[K]`.
//! - [`StandardEncoder`] (the deployed path): MLP(o^H) gives one token, a CNN over d gives
//!   `H/8 x W/8` tokens; a pre-norm transformer encoder mixes them; the proprio token's output
//!   and the mean depth token feed a GRU whose state resets at episode starts inside the
//!   sequence ([`MaskedGru`]); linear heads give v_hat (3), z_hat (VAE mean, log-variance),
//!   z_hat_f and z_hat_c.
//! - [`SurroundEncoder`]: MLP(s_t) is the query, one token per cube face (CNN, mean-pooled)
//!   and one for the foot depth (MLP) are key and value of a cross-attention whose Add & Norm
//!   skips only the visual embedding (the mean visual token), then a feed-forward Add & Norm
//!   and a head to z_c. The `wo_ca` ablation replaces it by self-attention over
//!   [query, visual tokens].
//! - [`Critic`]: its own MLP(s_t), CNN(m_t) and foot tokens fused by a transformer layer, then
//!   an MLP to V (no weights shared with the surroundings encoder).
//! - Policy: MLP([o_t, v_hat, z_hat mean, z_hat_f, z_hat_c]) -> 12 means, learned log-std.
//!
//! Every convolution has kernel = stride (a patch embedding): a reshape plus a matmul,
//! fast on every backend and one ONNX Conv. Frames repeat across the policy steps of a 10 Hz
//! camera, so the CNNs run once per unique frame of a pool and the tokens are gathered by
//! index ([`PsNet::encode_depth_pool`] for the depth, [`Privileged`] for the cube maps).
use crate::fused;
use crate::model::{Mlp, elu};
use burn::module::{Module, Param};
use burn::nn::{LayerNorm, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use gallop_proto::obs_spec::{FRAME_DIM, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};

// The `[learner.psnet]` and `[learner.losses]` sections live with the rest of the config.
pub use crate::aux_loss::{AuxLosses, AuxTargets, collapse_metric, kl_standard_normal, neg_cosine};
use crate::config::SurroundAttention;
pub use crate::config::{LossWeights, PsNetConfig};

/// A convolution whose kernel equals its stride: `[B, C, H, W] -> [B, C_out, H/k, W/k]`.
#[derive(Module, Debug)]
pub struct PatchConv {
    /// `[C k k] -> C_out`.
    pub proj: Linear,
    /// Kernel and stride.
    pub k: usize,
}

impl PatchConv {
    /// A fresh layer.
    pub fn new(c_in: usize, c_out: usize, k: usize, device: &Device) -> Self {
        Self { proj: LinearConfig::new(c_in * k * k, c_out).init(device), k }
    }

    /// The convolution.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let k = self.k;
        let (ho, wo) = (h / k, w / k);
        let patches = x
            .reshape([b, c, ho, k, wo, k])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b * ho * wo, c * k * k]);
        let y = fused::linear(&self.proj, patches);
        let co = y.dims()[1];
        y.reshape([b, ho, wo, co]).permute([0, 3, 1, 2])
    }
}

/// Two patch convolutions (k 4 then 2, ELU after each): an image to `H/8 x W/8` tokens.
#[derive(Module, Debug)]
pub struct Cnn {
    /// 1 -> conv_channels, k 4.
    pub c1: PatchConv,
    /// conv_channels -> token, k 2.
    pub c2: PatchConv,
}

impl Cnn {
    /// A fresh CNN.
    pub fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        Self {
            c1: PatchConv::new(1, cfg.conv_channels, 4, device),
            c2: PatchConv::new(cfg.conv_channels, cfg.token, 2, device),
        }
    }

    /// `[B, H, W]` depth (metres) -> `[B, H/8 * W/8, token]`.
    pub fn forward(&self, img: Tensor<3>) -> Tensor<3> {
        let [b, h, w] = img.dims();
        let x = elu(self.c1.forward(img.reshape([b, 1, h, w])));
        let x = elu(self.c2.forward(x));
        let [_, c, ho, wo] = x.dims();
        x.reshape([b, c, ho * wo]).swap_dims(1, 2)
    }
}

/// Multi-head scaled dot-product attention.
#[derive(Module, Debug)]
pub struct Attention {
    /// Query projection.
    pub q: Linear,
    /// Key projection.
    pub k: Linear,
    /// Value projection.
    pub v: Linear,
    /// Output projection.
    pub o: Linear,
    /// Heads.
    pub heads: usize,
}

impl Attention {
    /// A fresh block of width `d`.
    pub fn new(d: usize, heads: usize, device: &Device) -> Self {
        let l = || LinearConfig::new(d, d).init(device);
        Self { q: l(), k: l(), v: l(), o: l(), heads }
    }

    /// `query [B, Lq, D]` attends over `kv [B, Lk, D]` -> `[B, Lq, D]`.
    pub fn forward(&self, query: Tensor<3>, kv: Tensor<3>) -> Tensor<3> {
        let q = fused::linear(&self.q, query);
        let k = fused::linear(&self.k, kv.clone());
        let v = fused::linear(&self.v, kv);
        let ctx = fused::attention(q, k, v, self.heads);
        fused::linear(&self.o, ctx)
    }
}

/// A pre-norm transformer encoder layer: x + Attn(LN x), then x + FF(LN x) (ELU).
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Norm before attention.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// Norm before the feed-forward.
    pub norm2: LayerNorm,
    /// Feed-forward in.
    pub ff1: Linear,
    /// Feed-forward out.
    pub ff2: Linear,
}

impl EncoderLayer {
    /// A fresh layer.
    pub fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        let d = cfg.token;
        Self {
            norm1: fused::layer_norm_layer(d, device),
            attn: Attention::new(d, cfg.heads, device),
            norm2: fused::layer_norm_layer(d, device),
            ff1: LinearConfig::new(d, cfg.ff).init(device),
            ff2: LinearConfig::new(cfg.ff, d).init(device),
        }
    }

    /// `[B, L, D] -> [B, L, D]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let n = fused::layer_norm(&self.norm1, x.clone());
        let x = x + self.attn.forward(n.clone(), n);
        let n = fused::layer_norm(&self.norm2, x.clone());
        x.clone() + fused::linear(&self.ff2, elu(fused::linear(&self.ff1, n)))
    }
}

/// A GRU cell (PyTorch's gate layout: reset, update, new) whose state is zeroed where an
/// episode starts, so a sequence may cross episode boundaries.
#[derive(Module, Debug)]
pub struct MaskedGru {
    /// Input to the three gates.
    pub wx: Linear,
    /// State to the three gates.
    pub wh: Linear,
    /// Hidden size.
    pub hidden: usize,
}

impl MaskedGru {
    /// A fresh cell.
    pub fn new(input: usize, hidden: usize, device: &Device) -> Self {
        Self {
            wx: LinearConfig::new(input, 3 * hidden).init(device),
            wh: LinearConfig::new(hidden, 3 * hidden).init(device),
            hidden,
        }
    }

    /// One step from the input's gate pre-activations `gx = W_x x + b_x` `[B, 3H]` and the
    /// state `h [B, H]` -> `h' [B, H]`.
    pub fn step(&self, gx: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
        let hd = self.hidden;
        let gh = fused::linear(&self.wh, h.clone());
        let b = h.dims()[0];
        let part = |g: &Tensor<2>, i: usize| g.clone().slice([0..b, i * hd..(i + 1) * hd]);
        // Reset and update gates in one sigmoid over their 2H columns.
        let rz = fused::sigmoid(
            gx.clone().slice([0..b, 0..2 * hd]) + gh.clone().slice([0..b, 0..2 * hd]),
        );
        let r = rz.clone().slice([0..b, 0..hd]);
        let z = rz.slice([0..b, hd..2 * hd]);
        let n = fused::tanh(part(&gx, 2) + r * part(&gh, 2));
        // h' = (1 - z) n + z h
        n.clone() + z * (h - n)
    }

    /// A sequence `x [T * B, in]` (row `t * B + b`) from `h0 [B, H]`; `keep [T * B]` is 0
    /// where an episode starts at that step (the state is zeroed before the step), else 1.
    /// Returns every output `[T * B, H]` and the final state.
    pub fn forward_seq(
        &self,
        x: Tensor<2>,
        h0: Tensor<2>,
        keep: Tensor<1>,
        t: usize,
    ) -> (Tensor<2>, Tensor<2>) {
        let n = x.dims()[0];
        let b = n / t;
        // The input projection does not depend on the state: one matmul for every step
        // (as cuDNN's GRU), then only the state projection runs inside the loop.
        let gx = fused::linear(&self.wx, x);
        if let Some(out) = fused::gru_scan(gx.clone(), h0.clone(), &self.wh, &keep, t) {
            let last = out.clone().slice([(t - 1) * b..t * b, 0..self.hidden]);
            return (out, last);
        }
        self.scan_reference(gx, h0, keep, t)
    }

    /// The scan as a loop of [`Self::step`] over burn's ops (what `fused::gru_scan` computes
    /// in one op on flex; its tests compare the two).
    pub fn scan_reference(
        &self,
        gx: Tensor<2>,
        h0: Tensor<2>,
        keep: Tensor<1>,
        t: usize,
    ) -> (Tensor<2>, Tensor<2>) {
        let [n, g] = gx.dims();
        let b = n / t;
        let mut h = h0;
        let mut outs = Vec::with_capacity(t);
        for s in 0..t {
            let gs = gx.clone().slice([s * b..(s + 1) * b, 0..g]);
            // burn's slice takes one range per dimension: this tensor has one.
            #[allow(clippy::single_range_in_vec_init)]
            let ks = keep.clone().slice([s * b..(s + 1) * b]).reshape([b, 1]);
            h = self.step(gs, h * ks);
            outs.push(h.clone());
        }
        (Tensor::cat(outs, 0), h)
    }
}

/// The latent the standard-input encoder infers.
#[derive(Debug, Clone)]
pub struct Latent {
    /// `[N, 3]` estimated base velocity.
    pub v: Tensor<2>,
    /// `[N, z]` VAE mean.
    pub z_mu: Tensor<2>,
    /// `[N, z]` VAE log-variance.
    pub z_logvar: Tensor<2>,
    /// `[N, z_f]`.
    pub z_f: Tensor<2>,
    /// `[N, z_c]`.
    pub z_c: Tensor<2>,
}

/// The deployed encoder: proprioception history + front depth -> latent, through a GRU.
#[derive(Module, Debug)]
pub struct StandardEncoder {
    /// o^H -> one token.
    pub proprio: Mlp,
    /// Depth -> tokens.
    pub depth: Cnn,
    /// Learned position embedding `[1, 1 + L, D]`.
    pub pos: Param<Tensor<3>>,
    /// Transformer encoder layers.
    pub layers: Vec<EncoderLayer>,
    /// Recurrent core over [proprio token, mean depth token].
    pub gru: MaskedGru,
    /// GRU state -> [v (3), z mean, z log-variance, z_f, z_c].
    pub head: Linear,
}

/// The surroundings encoder (privileged side of the contrastive pair).
#[derive(Module, Debug)]
pub struct SurroundEncoder {
    /// s_t -> the query token.
    pub query: Mlp,
    /// Each cube face -> tokens (mean-pooled to one per face).
    pub faces: Cnn,
    /// Foot depth -> one token.
    pub foot: Mlp,
    /// Cross-attention (query over the visual tokens).
    pub cross: Attention,
    /// Add & Norm after the attention (skip: the mean visual token).
    pub norm1: LayerNorm,
    /// Feed-forward in.
    pub ff1: Linear,
    /// Feed-forward out.
    pub ff2: Linear,
    /// Add & Norm after the feed-forward.
    pub norm2: LayerNorm,
    /// The `wo_ca` ablation: self-attention over [query, visual tokens] instead.
    pub self_attn: Vec<EncoderLayer>,
    /// -> z_c.
    pub head: Linear,
}

/// The value network's encoder and head.
#[derive(Module, Debug)]
pub struct Critic {
    /// s_t -> token.
    pub state: Mlp,
    /// Cube faces -> tokens.
    pub faces: Cnn,
    /// Foot depth -> token.
    pub foot: Mlp,
    /// Fusion.
    pub fusion: EncoderLayer,
    /// [state token out, mean visual token out] -> V.
    pub value: Mlp,
}

/// MOVE's whole network.
#[derive(Module, Debug)]
pub struct PsNet {
    /// Deployed encoder.
    pub encoder: StandardEncoder,
    /// z_hat -> o_{t+1} (45).
    pub decode_obs: Mlp,
    /// z_hat_f -> the front cube face (S x S).
    pub decode_front: Mlp,
    /// Privileged encoder.
    pub surround: SurroundEncoder,
    /// SimSiam predictor, shared by both sides.
    pub predictor: Mlp,
    /// [o_t, v_hat, z mean, z_f, z_c] -> 12 means.
    pub policy: Mlp,
    /// Value.
    pub critic: Critic,
    /// Per-joint log-std.
    pub log_std: Param<Tensor<1>>,
    /// Sizes (not trained).
    #[module(skip)]
    pub sizes: [usize; 8],
}

/// Sizes carried in the module: [H, W, S, K, z, z_f, z_c, gru].
fn sizes(cfg: &PsNetConfig) -> [usize; 8] {
    [cfg.depth[0], cfg.depth[1], cfg.cube, cfg.foot, cfg.z, cfg.z_f, cfg.z_c, cfg.gru]
}

fn mean_tokens(x: Tensor<3>) -> Tensor<3> {
    x.mean_dim(1)
}

/// One token per cube face: `cube [G, 5, S, S]` -> `[G, 5, D]` (each face's CNN tokens
/// mean-pooled).
pub fn face_tokens(cnn: &Cnn, cube: Tensor<4>) -> Tensor<3> {
    let [g, f, s, _] = cube.dims();
    let faces = mean_tokens(cnn.forward(cube.reshape([g * f, s, s])));
    let d = faces.dims()[2];
    faces.reshape([g, f, d])
}

/// The privileged inputs of N transitions: s_t, the cube maps as a pool of unique frames with
/// an index per transition (the cube CNNs run once per unique frame), the foot depth.
#[derive(Debug, Clone)]
pub struct Privileged {
    /// `[N, 48]`.
    pub s: Tensor<2>,
    /// `[G, 5, S, S]` unique cube maps.
    pub cube_pool: Tensor<4>,
    /// `[N]` index into `cube_pool`.
    pub cube_index: Tensor<1, Int>,
    /// `[N, K]`.
    pub foot: Tensor<2>,
}

impl Privileged {
    /// Every transition with its own cube map (index = identity).
    pub fn unpooled(s: Tensor<2>, cube: Tensor<4>, foot: Tensor<2>) -> Self {
        let n = cube.dims()[0];
        let device = cube.device();
        let cube_index = Tensor::<1, Int>::from_data(
            TensorData::new((0..n as i64).collect::<Vec<_>>(), [n]),
            &device,
        );
        Self { s, cube_pool: cube, cube_index, foot }
    }

    /// The face tokens of every transition through `cnn`.
    fn faces(&self, cnn: &Cnn) -> Tensor<3> {
        face_tokens(cnn, self.cube_pool.clone()).select(0, self.cube_index.clone())
    }
}

impl SurroundEncoder {
    fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        let d = cfg.token;
        Self {
            query: Mlp::new(PRIVILEGED_OBS_DIM, &[d], d, device),
            faces: Cnn::new(cfg, device),
            foot: Mlp::new(cfg.foot, &[d], d, device),
            cross: Attention::new(d, cfg.heads, device),
            norm1: fused::layer_norm_layer(d, device),
            ff1: LinearConfig::new(d, cfg.ff).init(device),
            ff2: LinearConfig::new(cfg.ff, d).init(device),
            norm2: fused::layer_norm_layer(d, device),
            self_attn: if cfg.surround_attention == SurroundAttention::SelfAttention {
                vec![EncoderLayer::new(cfg, device)]
            } else {
                vec![]
            },
            head: LinearConfig::new(d, cfg.z_c).init(device),
        }
    }

    /// The visual tokens: one per cube face, one for the feet -> `[N, 6, D]`.
    pub fn visual(&self, p: &Privileged) -> Tensor<3> {
        let faces = p.faces(&self.faces);
        let [n, _, d] = faces.dims();
        let foot = self.foot.forward(p.foot.clone()).reshape([n, 1, d]);
        Tensor::cat(vec![faces, foot], 1)
    }

    /// The block after the tokens: `query [N, 1, D]`, `visual [N, L, D]` -> `[N, D]`.
    pub fn attend(&self, query: Tensor<3>, visual: Tensor<3>) -> Tensor<2> {
        let n = query.dims()[0];
        let d = query.dims()[2];
        let x = if self.self_attn.is_empty() {
            // Add & Norm whose skip path is the visual embedding only (not the query).
            let x = fused::layer_norm(
                &self.norm1,
                mean_tokens(visual.clone()) + self.cross.forward(query, visual),
            );
            fused::layer_norm(
                &self.norm2,
                x.clone() + fused::linear(&self.ff2, elu(fused::linear(&self.ff1, x))),
            )
        } else {
            let mut x = Tensor::cat(vec![query, visual], 1);
            for l in &self.self_attn {
                x = l.forward(x);
            }
            x.narrow(1, 0, 1)
        };
        x.reshape([n, d])
    }

    /// The privileged inputs -> z_c `[N, z_c]`.
    pub fn forward(&self, p: &Privileged) -> Tensor<2> {
        let n = p.s.dims()[0];
        let q = self.query.forward(p.s.clone());
        let d = q.dims()[1];
        let x = self.attend(q.reshape([n, 1, d]), self.visual(p));
        fused::linear(&self.head, x)
    }
}

impl Critic {
    fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        let d = cfg.token;
        Self {
            state: Mlp::new(PRIVILEGED_OBS_DIM, &[d], d, device),
            faces: Cnn::new(cfg, device),
            foot: Mlp::new(cfg.foot, &[d], d, device),
            fusion: EncoderLayer::new(cfg, device),
            value: Mlp::new(2 * d, &cfg.critic_hidden, 1, device),
        }
    }

    /// The privileged inputs -> V `[N]`.
    pub fn forward(&self, p: &Privileged) -> Tensor<1> {
        let st = self.state.forward(p.s.clone());
        let [n, d] = st.dims();
        let faces = p.faces(&self.faces);
        let f = faces.dims()[1];
        let foot = self.foot.forward(p.foot.clone()).reshape([n, 1, d]);
        let x = self.fusion.forward(Tensor::cat(vec![st.reshape([n, 1, d]), faces, foot], 1));
        let first = x.clone().narrow(1, 0, 1).reshape([n, d]);
        let rest = mean_tokens(x.narrow(1, 1, f + 1)).reshape([n, d]);
        self.value.forward(Tensor::cat(vec![first, rest], 1)).reshape([n])
    }
}

impl StandardEncoder {
    fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        let d = cfg.token;
        let l = (cfg.depth[0] / 8) * (cfg.depth[1] / 8);
        let pos = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f32; (1 + l) * d], [1, 1 + l, d]),
            device,
        )
        .require_grad();
        Self {
            proprio: Mlp::new(POLICY_OBS_DIM, &[cfg.token * 2], d, device),
            depth: Cnn::new(cfg, device),
            pos: Param::from_tensor(pos),
            layers: (0..cfg.layers).map(|_| EncoderLayer::new(cfg, device)).collect(),
            gru: MaskedGru::new(2 * d, cfg.gru, device),
            head: LinearConfig::new(cfg.gru, 3 + 2 * cfg.z + cfg.z_f + cfg.z_c).init(device),
        }
    }

    /// The transformer over [proprio token, depth tokens] -> the GRU input `[N, 2 D]`.
    /// `hist [N, 450]`, `depth_tokens [N, L, D]`.
    pub fn fuse(&self, hist: Tensor<2>, depth_tokens: Tensor<3>) -> Tensor<2> {
        let n = hist.dims()[0];
        let p = self.proprio.forward(hist);
        let d = p.dims()[1];
        let l = depth_tokens.dims()[1];
        let mut x = Tensor::cat(vec![p.reshape([n, 1, d]), depth_tokens], 1) + self.pos.val();
        for layer in &self.layers {
            x = layer.forward(x);
        }
        let first = x.clone().narrow(1, 0, 1).reshape([n, d]);
        let rest = mean_tokens(x.narrow(1, 1, l)).reshape([n, d]);
        Tensor::cat(vec![first, rest], 1)
    }

    /// GRU states `[N, G]` -> the latent heads.
    pub fn heads(&self, h: Tensor<2>, sizes: &[usize; 8]) -> Latent {
        let [z, zf, zc] = [sizes[4], sizes[5], sizes[6]];
        let y = fused::linear(&self.head, h);
        let n = y.dims()[0];
        let mut at = 0;
        let mut take = |w: usize| {
            let part = y.clone().slice([0..n, at..at + w]);
            at += w;
            part
        };
        Latent { v: take(3), z_mu: take(z), z_logvar: take(z), z_f: take(zf), z_c: take(zc) }
    }
}

impl PsNet {
    /// A fresh network.
    pub fn new(cfg: &PsNetConfig, device: &Device) -> Self {
        let log_std = Tensor::<1>::from_data(
            TensorData::new(vec![cfg.init_std.ln(); NUM_JOINTS], [NUM_JOINTS]),
            device,
        )
        .require_grad();
        Self {
            encoder: StandardEncoder::new(cfg, device),
            decode_obs: Mlp::new(cfg.z, &cfg.decoder_hidden, FRAME_DIM, device),
            decode_front: Mlp::new(cfg.z_f, &cfg.decoder_hidden, cfg.cube * cfg.cube, device),
            surround: SurroundEncoder::new(cfg, device),
            predictor: Mlp::new(cfg.z_c, &cfg.decoder_hidden, cfg.z_c, device),
            policy: Mlp::new(
                FRAME_DIM + 3 + cfg.z + cfg.z_f + cfg.z_c,
                &cfg.actor_hidden,
                NUM_JOINTS,
                device,
            ),
            critic: Critic::new(cfg, device),
            log_std: Param::from_tensor(log_std),
            sizes: sizes(cfg),
        }
    }

    /// The depth tokens of every transition, the CNN run once per unique frame:
    /// `frames [F, H, W]`, `index [N]` -> `[N, L, D]`.
    pub fn encode_depth_pool(&self, frames: Tensor<3>, index: Tensor<1, Int>) -> Tensor<3> {
        self.encoder.depth.forward(frames).select(0, index)
    }

    /// The standard-input encoder over a sequence: `hist [T * B, 450]`, depth tokens
    /// `[T * B, L, D]`, `h0 [B, G]`, `keep [T * B]` (0 at episode starts) -> latent, final state.
    pub fn encode(
        &self,
        hist: Tensor<2>,
        depth_tokens: Tensor<3>,
        h0: Tensor<2>,
        keep: Tensor<1>,
        t: usize,
    ) -> (Latent, Tensor<2>) {
        let x = self.encoder.fuse(hist, depth_tokens);
        let (h, last) = self.encoder.gru.forward_seq(x, h0, keep, t);
        (self.encoder.heads(h, &self.sizes), last)
    }

    /// Action means from the history `[N, 450]` (its newest frame is o_t) and the latent
    /// (its mean z: PPO's log-probs use the mean, as the deployed policy does).
    pub fn act(&self, hist: Tensor<2>, lat: &Latent) -> Tensor<2> {
        let frame = hist.narrow(1, POLICY_OBS_DIM - FRAME_DIM, FRAME_DIM);
        self.policy.forward(Tensor::cat(
            vec![frame, lat.v.clone(), lat.z_mu.clone(), lat.z_f.clone(), lat.z_c.clone()],
            1,
        ))
    }

    /// `[12]` log-std.
    pub fn log_std(&self) -> Tensor<1> {
        self.log_std.val()
    }

    /// The auxiliary losses on a sequence batch (per-element means).
    pub fn aux_losses(
        &self,
        lat: &Latent,
        t: &AuxTargets,
        prv: &Privileged,
        ablation: &LossWeights,
    ) -> AuxLosses {
        // VAE: KL(N(mu, sigma^2) || N(0, I)) = -1/2 (1 + log sigma^2 - mu^2 - sigma^2), mean.
        let kl = kl_standard_normal(lat.z_mu.clone(), lat.z_logvar.clone());
        // o_{t+1} from z_hat (its mean), masked where the successor belongs to a new episode.
        let pred = self.decode_obs.forward(lat.z_mu.clone());
        let mask = t.next_mask.clone().unsqueeze_dim::<2>(1);
        let denom = (t.next_mask.clone().sum() * FRAME_DIM as f64).clamp_min(1.0);
        let obs = ((pred - t.next_frame.clone()).powi_scalar(2) * mask).sum() / denom;
        let vel = (lat.v.clone() - t.velocity.clone()).powi_scalar(2).mean();
        let front =
            (self.decode_front.forward(lat.z_f.clone()) - t.front.clone()).powi_scalar(2).mean();
        // SimSiam, both directions, stop-gradient on each target.
        let contrast = if ablation.contrast > 0.0 {
            let z_c = self.surround.forward(prv);
            let p = self.predictor.forward(z_c.clone());
            let p_hat = self.predictor.forward(lat.z_c.clone());
            neg_cosine(p, lat.z_c.clone().detach()) + neg_cosine(p_hat, z_c.detach())
        } else {
            Tensor::zeros([1], &lat.z_c.device())
        };
        AuxLosses { kl, obs, vel, front, contrast }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collapse_metric_separates_collapsed_from_spread_latents() {
        // All rows the same direction: collapsed, std 0.
        let same: Vec<f32> = (0..64).flat_map(|_| [1.0, 2.0, 0.5, -1.0]).collect();
        assert!(collapse_metric(&same, 4) < 1e-6);
        // Rows spread over the sphere: close to 1/sqrt(d).
        let mut s = 1u32;
        let spread: Vec<f32> = (0..4000 * 16)
            .map(|_| {
                // Sum of uniforms: roughly Gaussian.
                (0..6)
                    .map(|_| {
                        s ^= s << 13;
                        s ^= s >> 17;
                        s ^= s << 5;
                        s as f32 / u32::MAX as f32 - 0.5
                    })
                    .sum::<f32>()
            })
            .collect();
        let m = collapse_metric(&spread, 16);
        assert!((m - 0.25).abs() < 0.02, "{m}");
    }
}
