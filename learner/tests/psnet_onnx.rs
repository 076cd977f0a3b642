//! PS-Net's exported ONNX, run step by step by tract, equals the burn forward over a
//! 24-step sequence with an episode reset in the middle.
use burn::module::{Module, Param};
use burn::tensor::{Tensor, TensorData};
use gallop_learner::export::test_manifest;
use gallop_learner::export_psnet::export_psnet_onnx;
use gallop_learner::optim::host;
use gallop_learner::ppo::default_device;
use gallop_learner::psnet::{PsNet, PsNetConfig};
use gallop_proto::obs_spec::POLICY_OBS_DIM;
use tract_onnx::prelude::*;

fn rand(seed: u64, n: usize) -> Vec<f32> {
    gallop_learner::rng::SplitMix64::new(seed).uniform_vec(n)
}

#[test]
fn tract_matches_burn_over_a_sequence_with_a_reset() {
    let d = default_device();
    let cfg = PsNetConfig::small();
    let mut net = PsNet::new(&cfg, &d);
    // A non-zero position embedding, so the export must carry it.
    let pos = net.encoder.pos.val();
    let dims = pos.dims();
    let n = dims.iter().product();
    net.encoder.pos = Param::from_tensor(Tensor::from_data(
        TensorData::new(rand(3, n).iter().map(|x| 0.3 * x).collect::<Vec<_>>(), dims),
        &d,
    ));
    let net = net.valid();
    let (t, b) = (24, 2);
    let [h, w] = cfg.depth;
    let g = cfg.gru;
    let hist = rand(5, t * b * POLICY_OBS_DIM);
    let depth: Vec<f32> = rand(7, t * b * h * w).iter().map(|x| 1.0 + x).collect();
    // Env 1 starts a new episode at step 12.
    let keep: Vec<f32> = (0..t * b).map(|i| if i == 12 * b + 1 { 0.0 } else { 1.0 }).collect();
    let h0 = rand(9, b * g).iter().map(|x| 0.5 * x).collect::<Vec<_>>();

    let dev = burn::tensor::Device::flex();
    let ht = Tensor::<2>::from_data(TensorData::new(hist.clone(), [t * b, POLICY_OBS_DIM]), &dev);
    let dt = Tensor::<3>::from_data(TensorData::new(depth.clone(), [t * b, h, w]), &dev);
    let tokens = net.encoder.depth.forward(dt);
    let (lat, _) = net.encode(
        ht.clone(),
        tokens,
        Tensor::from_data(TensorData::new(h0.clone(), [b, g]), &dev),
        Tensor::from_data(TensorData::new(keep.clone(), [t * b]), &dev),
        t,
    );
    let want_actions = host(net.act(ht, &lat));
    let want_v = host(lat.v.clone());
    let want_zc = host(lat.z_c.clone());
    let zc_dim = cfg.z_c;

    let m = test_manifest(vec![g as u32]);
    let onnx = export_psnet_onnx(&net, &m);
    let plan = tract_onnx::onnx()
        .model_for_read(&mut &onnx[..])
        .and_then(|m| m.with_input_fact(0, f32::fact([b, POLICY_OBS_DIM]).into()))
        .and_then(|m| m.with_input_fact(1, f32::fact([b, h, w]).into()))
        .and_then(|m| m.with_input_fact(2, f32::fact([b, g]).into()))
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .unwrap();
    let mut state = h0;
    let mut worst = 0.0f32;
    for s in 0..t {
        // The deploy loop's reset: a new episode starts from a zero state.
        for e in 0..b {
            if keep[s * b + e] == 0.0 {
                state[e * g..(e + 1) * g].fill(0.0);
            }
        }
        let o = tract_ndarray::Array2::from_shape_vec(
            (b, POLICY_OBS_DIM),
            hist[s * b * POLICY_OBS_DIM..(s + 1) * b * POLICY_OBS_DIM].to_vec(),
        )
        .unwrap();
        let dd = tract_ndarray::Array3::from_shape_vec(
            (b, h, w),
            depth[s * b * h * w..(s + 1) * b * h * w].to_vec(),
        )
        .unwrap();
        let st = tract_ndarray::Array2::from_shape_vec((b, g), state.clone()).unwrap();
        let out = plan
            .run(tvec!(
                tract_onnx::prelude::Tensor::from(o).into(),
                tract_onnx::prelude::Tensor::from(dd).into(),
                tract_onnx::prelude::Tensor::from(st).into()
            ))
            .unwrap();
        let get = |i: usize| {
            out[i].to_plain_array_view::<f32>().unwrap().iter().copied().collect::<Vec<f32>>()
        };
        let (a, ns, v, zc) = (get(0), get(1), get(2), get(3));
        assert_eq!(zc.len(), b * zc_dim, "the z_c output (the Table I collapse metric)");
        for k in 0..b * zc_dim {
            worst = worst.max((zc[k] - want_zc[s * b * zc_dim + k]).abs());
        }
        for k in 0..b * 12 {
            worst = worst.max((a[k] - want_actions[s * b * 12 + k]).abs());
        }
        for k in 0..b * 3 {
            worst = worst.max((v[k] - want_v[s * b * 3 + k]).abs());
        }
        state = ns;
    }
    assert!(worst <= 1e-4, "max abs diff {worst}");
    eprintln!("tract vs burn over {t} steps: max abs diff {worst:.2e}");
}
