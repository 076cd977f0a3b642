//! PS-Net: the structure the method depends on (stop-gradient, the cross-attention skip,
//! the VAE KL, the masked GRU) and that every auxiliary loss trains.
use burn::module::{Module, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use gallop_learner::optim::{Adam, host, read_grads};
use gallop_learner::ppo::default_device;
use gallop_learner::psnet::*;
use gallop_proto::obs_spec::{FRAME_DIM, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};

type Rand = gallop_learner::rng::SplitMix64;

fn t2(v: Vec<f32>, r: usize, c: usize, d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [r, c]), d)
}

fn t1(v: Vec<f32>, d: &Device) -> Tensor<1> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), d)
}

/// A fixed synthetic sequence batch for the small preset.
struct Synth {
    t: usize,
    b: usize,
    hist: Vec<f32>,
    frames: Vec<f32>,
    index: Vec<i64>,
    keep: Vec<f32>,
    prv: Vec<f32>,
    cube: Vec<f32>,
    foot: Vec<f32>,
    next: Vec<f32>,
    next_mask: Vec<f32>,
    vel: Vec<f32>,
}

fn synth(cfg: &PsNetConfig, t: usize, b: usize) -> Synth {
    let mut r = Rand::new(0x9e37_79b9);
    let n = t * b;
    let [h, w] = cfg.depth;
    let f = b * (t / 5 + 1);
    let s = cfg.cube;
    let prv = r.uniform_vec(n * PRIVILEGED_OBS_DIM);
    // The velocity target is a function of the inputs (here: of s_t), so it is learnable.
    let vel: Vec<f32> = (0..n)
        .flat_map(|i| (0..3).map(move |k| (i, k)))
        .map(|(i, k)| prv[i * PRIVILEGED_OBS_DIM + 45 + k])
        .collect();
    Synth {
        t,
        b,
        hist: r.uniform_vec(n * POLICY_OBS_DIM),
        frames: r.uniform_vec(f * h * w).into_iter().map(|x| 1.0 + x).collect(),
        index: (0..n).map(|i| ((i / b / 5) * b + i % b) as i64).collect(),
        keep: (0..n).map(|i| if i / b == t / 2 && i % b == 0 { 0.0 } else { 1.0 }).collect(),
        prv,
        cube: r.uniform_vec(n * 5 * s * s).into_iter().map(|x| 1.0 + x).collect(),
        foot: r.uniform_vec(n * cfg.foot).into_iter().map(|x| 0.5 + 0.5 * x).collect(),
        next: r.uniform_vec(n * FRAME_DIM),
        next_mask: (0..n).map(|i| (i % 7 != 0) as u8 as f32).collect(),
        vel,
    }
}

fn tensors(
    cfg: &PsNetConfig,
    s: &Synth,
    d: &Device,
) -> (Tensor<2>, Tensor<3>, Tensor<1, Int>, Tensor<1>, Tensor<2>, Tensor<4>, Tensor<2>, AuxTargets)
{
    let n = s.t * s.b;
    let [h, w] = cfg.depth;
    let sz = cfg.cube;
    let frames = Tensor::<3>::from_data(
        TensorData::new(s.frames.clone(), [s.frames.len() / (h * w), h, w]),
        d,
    );
    let index = Tensor::<1, Int>::from_data(TensorData::new(s.index.clone(), [n]), d);
    let cube = Tensor::<4>::from_data(TensorData::new(s.cube.clone(), [n, 5, sz, sz]), d);
    let front: Vec<f32> =
        (0..n).flat_map(|i| s.cube[i * 5 * sz * sz..i * 5 * sz * sz + sz * sz].to_vec()).collect();
    let targets = AuxTargets {
        next_frame: t2(s.next.clone(), n, FRAME_DIM, d),
        next_mask: t1(s.next_mask.clone(), d),
        velocity: t2(s.vel.clone(), n, 3, d),
        front: t2(front, n, sz * sz, d),
    };
    (
        t2(s.hist.clone(), n, POLICY_OBS_DIM, d),
        frames,
        index,
        t1(s.keep.clone(), d),
        t2(s.prv.clone(), n, PRIVILEGED_OBS_DIM, d),
        cube,
        t2(s.foot.clone(), n, cfg.foot, d),
        targets,
    )
}

#[test]
fn full_preset_has_about_two_million_parameters() {
    let net = PsNet::new(&PsNetConfig::default(), &default_device());
    let p = net.num_params();
    assert!((1_500_000..3_000_000).contains(&p), "{p} parameters");
    PsNetConfig::default().validate().unwrap();
    let e = PsNetConfig { token: 30, ..PsNetConfig::default() }.validate().unwrap_err();
    assert!(e.contains("learner.psnet.token"), "{e}");
}

#[test]
fn vae_kl_matches_the_closed_form() {
    let d = Device::flex();
    let mut r = Rand::new(7);
    let (mu, lv) = (r.uniform_vec(40), r.uniform_vec(40));
    let got = kl_standard_normal(t2(mu.clone(), 4, 10, &d), t2(lv.clone(), 4, 10, &d))
        .into_scalar::<f32>();
    // KL(N(m, s^2) || N(0, 1)) = log(1/s) + (s^2 + m^2) / 2 - 1/2 per element.
    let want =
        mu.iter().zip(&lv).map(|(m, l)| -0.5 * l + ((l.exp() + m * m) / 2.0) - 0.5).sum::<f32>()
            / 40.0;
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    assert!(
        kl_standard_normal(t2(vec![0.0; 8], 2, 4, &d), t2(vec![0.0; 8], 2, 4, &d))
            .into_scalar::<f32>()
            .abs()
            < 1e-7
    );
}

#[test]
fn masked_gru_after_a_reset_equals_a_fresh_state() {
    let d = Device::flex();
    let gru = MaskedGru::new(5, 7, &d);
    let (t, b) = (6, 2);
    let mut r = Rand::new(11);
    let x = r.uniform_vec(t * b * 5);
    let h0 = r.uniform_vec(b * 7);
    // Env 0 starts a new episode at step 3.
    let keep: Vec<f32> = (0..t * b).map(|i| if i == 3 * b { 0.0 } else { 1.0 }).collect();
    let (out, _) =
        gru.forward_seq(t2(x.clone(), t * b, 5, &d), t2(h0.clone(), b, 7, &d), t1(keep, &d), t);
    let out = host(out);
    // The same env from a zero state over steps 3..6 only.
    let tail: Vec<f32> = (3..t).flat_map(|s| x[(s * b) * 5..(s * b + 1) * 5].to_vec()).collect();
    let (fresh, _) =
        gru.forward_seq(t2(tail, 3, 5, &d), t2(vec![0.0; 7], 1, 7, &d), t1(vec![1.0; 3], &d), 3);
    let fresh = host(fresh);
    for s in 3..t {
        for k in 0..7 {
            let a = out[(s * b) * 7 + k];
            let f = fresh[(s - 3) * 7 + k];
            assert!((a - f).abs() < 1e-6, "step {s} unit {k}: {a} vs {f}");
        }
    }
    // And env 1, not reset, carries its state: it differs from a fresh run.
    let (no_reset, _) =
        gru.forward_seq(t2(x, t * b, 5, &d), t2(h0, b, 7, &d), t1(vec![1.0; t * b], &d), t);
    assert_ne!(host(no_reset)[(3 * b) * 7], out[(3 * b) * 7], "the reset changed env 0");
}

#[test]
fn cross_attention_skip_carries_only_the_visual_embedding() {
    let d = default_device();
    let cfg = PsNetConfig::small();
    let mut net = PsNet::new(&cfg, &d);
    let mut r = Rand::new(5);
    let (n, dm) = (3, cfg.token);
    let visual = Tensor::<3>::from_data(TensorData::new(r.uniform_vec(n * 6 * dm), [n, 6, dm]), &d);
    let q1 = Tensor::<3>::from_data(TensorData::new(r.uniform_vec(n * dm), [n, 1, dm]), &d);
    let q2 = Tensor::<3>::from_data(TensorData::new(r.uniform_vec(n * dm), [n, 1, dm]), &d);
    let a = host(net.surround.attend(q1.clone(), visual.clone()));
    let b = host(net.surround.attend(q2.clone(), visual.clone()));
    assert!(
        a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-4),
        "the query matters through the attention"
    );
    // Silence the attention (zero its output projection): what is left is the skip path,
    // and it must not depend on the query at all.
    let o = &mut net.surround.cross.o;
    o.weight = Param::from_tensor(o.weight.val().zeros_like());
    o.bias = o.bias.take().map(|b| Param::from_tensor(b.val().zeros_like()));
    let a = host(net.surround.attend(q1, visual.clone()));
    let b = host(net.surround.attend(q2, visual.clone()));
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6),
        "the residual path carries the visual embedding only"
    );
    // ... and that path is Norm(mean visual token) followed by the feed-forward Add & Norm.
    let s = &net.surround;
    let x = s.norm1.forward(visual.mean_dim(1));
    let want =
        host(s.norm2.forward(
            x.clone() + s.ff2.forward(burn::tensor::activation::elu(s.ff1.forward(x), 1.0)),
        ));
    assert!(a.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-5));
}

/// Which parameter tensors of `net` got a non-zero gradient, per sub-module.
fn grads_reach(net: &PsNet, grads: &GradientsParams) -> (bool, bool) {
    let nonzero =
        |g: Vec<Option<Vec<f32>>>| g.iter().flatten().any(|v| v.iter().any(|x| *x != 0.0));
    (nonzero(read_grads(&net.encoder, grads)), nonzero(read_grads(&net.surround, grads)))
}

#[test]
fn stop_gradient_keeps_each_target_branch_out() {
    let d = default_device();
    let cfg = PsNetConfig::small();
    let net = PsNet::new(&cfg, &d);
    let s = synth(&cfg, 5, 2);
    let (hist, frames, index, keep, prv, cube, foot, _) = tensors(&cfg, &s, &d);
    let h0 = Tensor::zeros([s.b, cfg.gru], &d);
    let tokens = net.encode_depth_pool(frames, index);
    let (lat, _) = net.encode(hist, tokens, h0, keep, s.t);
    let z_c = net.surround.forward(&Privileged::unpooled(prv, cube, foot));
    // -cos(p, sg(z_hat_c)): trains the surroundings side (and the predictor), never the encoder.
    let l1 = neg_cosine(net.predictor.forward(z_c.clone()), lat.z_c.clone().detach());
    let g1 = GradientsParams::from_grads(l1.backward(), &net);
    assert_eq!(grads_reach(&net, &g1), (false, true));
    // -cos(p_hat, sg(z_c)): trains the standard-input encoder, never the surroundings side.
    let l2 = neg_cosine(net.predictor.forward(lat.z_c.clone()), z_c.detach());
    let g2 = GradientsParams::from_grads(l2.backward(), &net);
    assert_eq!(grads_reach(&net, &g2), (true, false));
}

#[test]
fn every_auxiliary_loss_decreases_on_a_fixed_batch() {
    let d = default_device();
    let cfg = PsNetConfig::small();
    let mut net = PsNet::new(&cfg, &d);
    let s = synth(&cfg, 10, 4);
    let w = LossWeights::default();
    let mut adam = Adam::default();
    let mut first = None;
    let mut last = [0.0f32; 5];
    for step in 0..250 {
        let (hist, frames, index, keep, prv, cube, foot, targets) = tensors(&cfg, &s, &d);
        let h0 = Tensor::zeros([s.b, cfg.gru], &d);
        let tokens = net.encode_depth_pool(frames, index);
        let (lat, _) = net.encode(hist, tokens, h0, keep, s.t);
        let aux = net.aux_losses(&lat, &targets, &Privileged::unpooled(prv, cube, foot), &w);
        let terms = [&aux.kl, &aux.obs, &aux.vel, &aux.front, &aux.contrast]
            .map(|x| x.clone().into_scalar::<f32>());
        assert!(terms.iter().all(|x| x.is_finite()), "step {step}: {terms:?}");
        if step == 0 {
            first = Some(terms);
        }
        last = terms;
        let grads = GradientsParams::from_grads(aux.total(&w).backward(), &net);
        net = adam.step(net, grads, 1e-3, 1.0).0;
    }
    let first = first.unwrap();
    let names = ["kl", "obs", "vel", "front", "contrast"];
    for k in 0..5 {
        // KL starts near 0 at init; it must at least stay small while the MSEs drop.
        if names[k] == "kl" {
            assert!(last[k] < first[k].max(0.05) + 0.05, "kl {} -> {}", first[k], last[k]);
        } else {
            assert!(
                last[k] < first[k] * 0.9,
                "{} did not decrease: {} -> {}",
                names[k],
                first[k],
                last[k]
            );
        }
    }
    eprintln!("aux losses {first:?} -> {last:?}");
}

/// The loss and every gradient of one step on the small preset: the auxiliary terms, the
/// action means and the value (what a PPO step backpropagates through).
fn step_grads(net: &PsNet, cfg: &PsNetConfig, s: &Synth) -> (f32, Vec<Option<Vec<f32>>>) {
    let d = default_device();
    let (hist, frames, index, keep, prv, cube, foot, targets) = tensors(cfg, s, &d);
    let tokens = net.encode_depth_pool(frames, index);
    let (lat, _) = net.encode(hist.clone(), tokens, Tensor::zeros([s.b, cfg.gru], &d), keep, s.t);
    let p = Privileged::unpooled(prv, cube, foot);
    let w = LossWeights::default();
    let aux = net.aux_losses(&lat, &targets, &p, &w);
    let loss = net.act(hist, &lat).powi_scalar(2).mean()
        + net.critic.forward(&p).powi_scalar(2).mean()
        + aux.total(&w);
    let value = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), net);
    (value, read_grads(net, &grads))
}

#[test]
fn burns_own_ops_the_gpu_path_give_the_fused_loss_and_gradients() {
    let cfg = PsNetConfig::small();
    let net = PsNet::new(&cfg, &default_device());
    let s = synth(&cfg, 10, 3);
    let (la, ga) = step_grads(&net, &cfg, &s);
    let (lb, gb) = gallop_learner::fused::reference_ops(|| step_grads(&net, &cfg, &s));
    assert!((la - lb).abs() <= 1e-4 * la.abs().max(1.0), "loss: fused {la} vs burn's ops {lb}");
    // Two paths (a vectorised exp against libm's, other summation orders) never agree to the
    // bit over a whole network: equality would mean reference_ops switched nothing.
    assert!(la != lb || ga != gb, "reference_ops ran the fused ops");
    assert_eq!(ga.len(), gb.len());
    for (i, (a, b)) in ga.iter().zip(&gb).enumerate() {
        let (Some(a), Some(b)) = (a, b) else {
            assert_eq!(a.is_some(), b.is_some(), "parameter {i}: a gradient on one path only");
            continue;
        };
        let scale = a.iter().map(|x| x.abs()).fold(0.0f32, f32::max).max(1e-6);
        let err = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(err <= 1e-3 * scale, "parameter {i}: gradients {err} apart (largest {scale})");
    }
}
