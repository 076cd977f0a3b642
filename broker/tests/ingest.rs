//! Over real gRPC: malformed chunks get INVALID_ARGUMENT, are counted, never reach the learner;
//! the policy-fetch API serves versions, tags and watches.
use gallop_broker::{BrokerConfig, server};
use gallop_proto::codec::{f32_tensor, i32_tensor, u8_tensor};
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{
    GetPolicyRequest, PolicySnapshot, PromoteRequest, PullRequest, SetTagRequest, StatsRequest,
    TrajectoryChunk, WatchRequest, get_policy_request,
};
use std::time::Duration;

fn chunk(t: usize, n: usize) -> TrajectoryChunk {
    TrajectoryChunk {
        actor_id: "test-actor".into(),
        chunk_seq: 0,
        policy_version: 1,
        num_steps: t as u32,
        num_envs: n as u32,
        observations: Some(f32_tensor(&vec![0.1; t * n * POLICY_OBS_DIM], &[t, n, POLICY_OBS_DIM])),
        privileged_observations: Some(f32_tensor(
            &vec![0.2; t * n * PRIVILEGED_OBS_DIM],
            &[t, n, PRIVILEGED_OBS_DIM],
        )),
        actions: Some(f32_tensor(&vec![0.0; t * n * NUM_JOINTS], &[t, n, NUM_JOINTS])),
        log_probs: Some(f32_tensor(&vec![-1.0; t * n], &[t, n])),
        rewards: Some(f32_tensor(&vec![0.5; t * n], &[t, n])),
        dones: Some(u8_tensor(&vec![0; t * n], &[t, n])),
        timeouts: Some(u8_tensor(&vec![0; t * n], &[t, n])),
        recurrent_state: Some(f32_tensor(&[], &[n, 0])),
        last_observations: Some(f32_tensor(&vec![0.0; n * POLICY_OBS_DIM], &[n, POLICY_OBS_DIM])),
        last_privileged_observations: Some(f32_tensor(
            &vec![0.0; n * PRIVILEGED_OBS_DIM],
            &[n, PRIVILEGED_OBS_DIM],
        )),
        episodes: None,
        ..Default::default()
    }
}

/// `chunk` with a sensor pool: 2 depth frames (4x6), 1 cube map (5x2x2), foot depth K = 4.
fn sensor_chunk(t: usize, n: usize) -> TrajectoryChunk {
    let mut c = chunk(t, n);
    c.depth_frames = Some(f32_tensor(&[1.0; 2 * 4 * 6], &[2, 4, 6]));
    c.depth_index = Some(i32_tensor(
        &(0..(t + 1) * n).map(|k| (k % 2) as i32).collect::<Vec<_>>(),
        &[t + 1, n],
    ));
    c.cube_frames = Some(f32_tensor(&[2.0; 5 * 4], &[1, 5, 2, 2]));
    c.cube_index = Some(i32_tensor(&vec![0; (t + 1) * n], &[t + 1, n]));
    c.foot_depth = Some(f32_tensor(&vec![0.02; (t + 1) * n * 4], &[t + 1, n, 4]));
    c
}

#[test]
fn sensor_pools_are_validated() {
    use gallop_broker::ingest::validate;
    let ok = sensor_chunk(3, 2);
    validate(&ok, 1 << 20, None).unwrap();
    let field = |c: &TrajectoryChunk| validate(c, 1 << 20, None).unwrap_err().field;
    let mut c = ok.clone();
    c.depth_index = Some(i32_tensor(&[0, 1, 2, 0, 0, 0, 0, 0], &[4, 2]));
    assert_eq!(field(&c), "depth_index", "index 2 points past a pool of 2");
    let mut c = ok.clone();
    let mut bad = vec![1.0; 48];
    bad[7] = f32::NAN;
    c.depth_frames = Some(f32_tensor(&bad, &[2, 4, 6]));
    let e = validate(&c, 1 << 20, None).unwrap_err();
    assert_eq!((e.field, e.kind()), ("depth_frames", "non_finite"));
    let mut c = ok.clone();
    c.cube_frames = None;
    assert_eq!(field(&c), "cube_frames", "all sensor fields or none");
    let mut c = ok.clone();
    c.foot_depth = Some(f32_tensor(&[-0.5; 3 * 2 * 4], &[3, 2, 4]));
    assert_eq!(field(&c), "foot_depth", "T + 1 rows, and no negative depth");
    let mut c = ok.clone();
    c.cube_frames = Some(f32_tensor(&[2.0; 4 * 4], &[1, 4, 2, 2]));
    assert_eq!(field(&c), "cube_frames", "five faces");
}

#[test]
fn a_terrain_scan_is_validated() {
    use gallop_broker::ingest::validate;
    let (t, n, d) = (3, 2, 5);
    let mut ok = chunk(t, n);
    ok.terrain_scan = Some(f32_tensor(&vec![-0.3; (t + 1) * n * d], &[t + 1, n, d]));
    validate(&ok, 1 << 20, None).unwrap();
    let mut c = ok.clone();
    c.terrain_scan = Some(f32_tensor(&vec![-0.3; t * n * d], &[t, n, d]));
    assert_eq!(validate(&c, 1 << 20, None).unwrap_err().field, "terrain_scan", "T + 1 rows");
    let mut bad = vec![0.0; (t + 1) * n * d];
    bad[3] = f32::INFINITY;
    c.terrain_scan = Some(f32_tensor(&bad, &[t + 1, n, d]));
    let e = validate(&c, 1 << 20, None).unwrap_err();
    assert_eq!((e.field, e.kind()), ("terrain_scan", "non_finite"));
}

async fn start() -> (String, tokio::sync::oneshot::Sender<()>, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let reg = dir.path().to_path_buf();
    tokio::spawn(async move {
        server::run(listener, BrokerConfig::default(), &Default::default(), &reg, |_| {}, async {
            let _ = rx.await;
        })
        .await
        .unwrap()
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    (url, tx, dir)
}

async fn send(url: &str, c: TrajectoryChunk) -> Result<u64, tonic::Status> {
    let mut client = TrajectoriesClient::connect(url.to_string())
        .await
        .unwrap()
        .max_encoding_message_size(64 << 20);
    client.ingest(tokio_stream::iter(vec![c])).await.map(|r| r.into_inner().accepted)
}

#[tokio::test]
async fn malformed_chunks_are_rejected_and_counted() {
    let (url, _stop, _dir) = start().await;
    assert_eq!(send(&url, chunk(4, 2)).await.unwrap(), 1);

    let mut wrong_shape = chunk(4, 2);
    wrong_shape.observations = Some(f32_tensor(&vec![0.0; 4 * 2 * 10], &[4, 2, 10]));
    let e = send(&url, wrong_shape).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("observations") && e.message().contains("shape"),
        "{}",
        e.message()
    );

    let mut nan = chunk(4, 2);
    let mut r = vec![0.5f32; 8];
    r[5] = f32::NAN;
    nan.rewards = Some(f32_tensor(&r, &[4, 2]));
    let e = send(&url, nan).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("rewards") && e.message().contains("non-finite"),
        "{}",
        e.message()
    );

    let mut bad_done = chunk(4, 2);
    bad_done.dones = Some(u8_tensor(&[0, 0, 2, 0, 0, 0, 0, 0], &[4, 2]));
    assert_eq!(send(&url, bad_done).await.unwrap_err().code(), tonic::Code::InvalidArgument);

    let mut client = TrajectoriesClient::connect(url.clone()).await.unwrap();
    let stats = client.stats(StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.chunks_accepted, 1);
    assert_eq!(stats.chunks_rejected, 3);
    assert_eq!(stats.queue_chunks, 1, "only the valid chunk is queued");
    assert_eq!(stats.rejected_by_reason.get("observations:shape"), Some(&1));
    assert_eq!(stats.rejected_by_reason.get("rewards:non_finite"), Some(&1));
    // The learner gets exactly the valid chunk and nothing else.
    let mut s =
        client.pull(PullRequest { count: 2, min_policy_version: 0 }).await.unwrap().into_inner();
    let first = s.message().await.unwrap().unwrap();
    assert!(
        first
            .rewards
            .unwrap()
            .data
            .chunks(4)
            .all(|b| f32::from_le_bytes(b.try_into().unwrap()) == 0.5)
    );
    assert!(
        tokio::time::timeout(Duration::from_millis(300), s.message()).await.is_err(),
        "no second chunk exists"
    );
}

#[tokio::test]
async fn policy_fetch_versions_tags_watch() {
    let (url, _stop, _dir) = start().await;
    let mut t = TrajectoriesClient::connect(url.clone()).await.unwrap();
    let mut f = PolicyFetchClient::connect(url.clone()).await.unwrap();
    let mut watch = f
        .watch(WatchRequest { tag: "latest".into(), after_version: 0 })
        .await
        .unwrap()
        .into_inner();
    let v1 = t
        .publish(PolicySnapshot { onnx: b"one".to_vec(), ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().version, v1.version);
    let v2 = t
        .publish(PolicySnapshot { onnx: b"two".to_vec(), ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().onnx, b"two");
    f.set_tag(SetTagRequest { tag: "stable".into(), version: v1.version }).await.unwrap();
    let p = f
        .get(GetPolicyRequest {
            selector: Some(get_policy_request::Selector::Tag("stable".into())),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((p.version, p.onnx.as_slice()), (v1.version, &b"one"[..]));
    // `promoted` moves only through Promote, which records who (an open broker: "open").
    let e =
        f.set_tag(SetTagRequest { tag: "promoted".into(), version: v1.version }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    let info = f
        .promote(PromoteRequest {
            version: v1.version,
            metric: "test".into(),
            score: 0.5,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.promotion.map(|p| p.by), Some("open".into()));
    let e = f
        .promote(PromoteRequest {
            version: v2.version,
            incumbent: v1.version,
            metric: "test".into(),
            score: 0.4,
            incumbent_score: 0.5,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    let e = f
        .get(GetPolicyRequest { selector: Some(get_policy_request::Selector::Version(77)) })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let e = f
        .get(GetPolicyRequest { selector: Some(get_policy_request::Selector::Tag("nope".into())) })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    assert_eq!(
        f.list(gallop_proto::pb::ListRequest {}).await.unwrap().into_inner().policies.len(),
        2
    );
    assert_eq!(v2.version, 2);
}

#[tokio::test]
async fn health_is_served() {
    let (url, _stop, _dir) = start().await;
    let channel = tonic::transport::Channel::from_shared(url).unwrap().connect().await.unwrap();
    let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
    let r = h
        .check(tonic_health::pb::HealthCheckRequest { service: "gallop.v1.Trajectories".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
}
