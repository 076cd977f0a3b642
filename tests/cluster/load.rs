//! The broker under load, as its own process (`gallop broker`): 64 concurrent actor streams
//! send fast synthetic chunks while a slow learner pulls and publishes. Its resident memory
//! stays under the queue bound + 100 MB, every stream gets through (no deadlock), no pulled
//! chunk is older than the lag cap, and hostile chunks (oversized, malformed) end their
//! stream with RESOURCE_EXHAUSTED / INVALID_ARGUMENT and never reach the learner.
//!
//! `GALLOP_LOAD_SECONDS` sets how long the load runs (default 20; the closing notes quote
//! longer runs).
use crate::common;

use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{PolicySnapshot, PullRequest, StatsRequest, TrajectoryChunk};
use std::io::BufRead;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

const STREAMS: usize = 64;
const QUEUE_BYTES: u64 = 16 << 20;
const MAX_LAG: u64 = 2;

/// The broker process; killed on drop.
struct Broker(std::process::Child);

impl Drop for Broker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Resident set size of `pid` in bytes.
fn rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .unwrap_or(0)
        * 1024
}

async fn client(url: &str) -> TrajectoriesClient<tonic::transport::Channel> {
    TrajectoriesClient::connect(url.to_string())
        .await
        .unwrap()
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20)
}

#[test]
fn sixty_four_streams_stay_inside_the_memory_bound_and_the_lag_cap() {
    let seconds: u64 =
        std::env::var("GALLOP_LOAD_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("load.toml");
    std::fs::write(&cfg, format!("[broker]\nqueue_bytes = {QUEUE_BYTES}\nmax_policy_lag = {MAX_LAG}\nmax_message_bytes = 1048576\nkeep_versions = 4\n")).unwrap();
    let mut child = common::gallop()
        .args(["broker", "--listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .arg("--registry")
        .arg(dir.path().join("registry"))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let broker = Broker(child);
    let mut lines = std::io::BufReader::new(stderr).lines();
    let addr = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| l.strip_prefix("gallop broker listening on ").map(str::to_string))
        .expect("the broker says where it listens");
    std::thread::spawn(move || lines.for_each(drop));
    let url = format!("http://{addr}");
    let pid = broker.0.id();
    let idle_rss = rss(pid);

    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    rt.block_on(async {
        // Version 1 exists before any chunk.
        let mut learner = client(&url).await;
        learner.publish(PolicySnapshot { onnx: b"v1".to_vec(), iteration: 1, ..Default::default() }).await.unwrap();
        let version = Arc::new(AtomicU64::new(1));
        let done = Arc::new(AtomicBool::new(false));
        let template = gallop_broker::ingest::zero_chunk(4, 16);
        let chunk_bytes = prost::Message::encoded_len(&template) as f64;

        // 64 actors, each on its own connection, sending as fast as the broker takes them,
        // every chunk tagged with the newest version it knows of.
        let mut actors = Vec::new();
        for k in 0..STREAMS {
            let (url, version, done, template) = (url.clone(), version.clone(), done.clone(), template.clone());
            actors.push(tokio::spawn(async move {
                let mut c = client(&url).await;
                let stream = futures::stream::unfold(0u64, move |seq| {
                    let (version, done, template) = (version.clone(), done.clone(), template.clone());
                    async move {
                        if done.load(Ordering::Relaxed) {
                            return None;
                        }
                        let chunk = TrajectoryChunk { actor_id: format!("load-{k}"), chunk_seq: seq, policy_version: version.load(Ordering::Relaxed), ..template };
                        Some((chunk, seq + 1))
                    }
                });
                c.ingest(stream).await.map(|r| r.into_inner().accepted)
            }));
        }

        // Hostile actors: one chunk over max_message_bytes, one with a NaN reward.
        let mut hostile = client(&url).await;
        let mut big = gallop_broker::ingest::zero_chunk(64, 16);
        big.actor_id = "hostile".into();
        let oversized = hostile.ingest(futures::stream::iter(vec![big])).await.unwrap_err();
        let mut bad = gallop_broker::ingest::zero_chunk(4, 16);
        bad.actor_id = "hostile".into();
        bad.rewards = Some(gallop_proto::codec::f32_tensor(&[f32::NAN; 64], &[4, 16]));
        let malformed = hostile.ingest(futures::stream::iter(vec![bad])).await.unwrap_err();

        // A slow learner: pulls 16 chunks, "trains" 50 ms, publishes; every pulled chunk
        // must be within the lag cap of the version it trains.
        // It runs until the actors have ended (they wait on a full queue, by design, while
        // nobody pulls); a pull with nothing left to come gives up after a second.
        let learner_done = Arc::new(AtomicBool::new(false));
        let (url2, version2, done2) = (url.clone(), version.clone(), learner_done.clone());
        let learner = tokio::spawn(async move {
            let mut c = client(&url2).await;
            let (mut pulled, mut worst_lag, mut hostile_seen) = (0u64, 0u64, 0u64);
            while !done2.load(Ordering::Relaxed) {
                let v = version2.load(Ordering::Relaxed);
                let mut s = c.pull(PullRequest { count: 16, min_policy_version: 0 }).await.unwrap().into_inner();
                while let Ok(Some(chunk)) = tokio::time::timeout(Duration::from_secs(1), s.message()).await.map(Result::unwrap) {
                    pulled += 1;
                    worst_lag = worst_lag.max(v.saturating_sub(chunk.policy_version));
                    hostile_seen += u64::from(chunk.actor_id == "hostile");
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
                let next = v + 1;
                c.publish(PolicySnapshot { onnx: format!("v{next}").into_bytes(), iteration: next, ..Default::default() }).await.unwrap();
                version2.store(next, Ordering::Relaxed);
            }
            (pulled, worst_lag, hostile_seen)
        });

        // Memory, sampled every 100 ms for the whole run.
        let t0 = Instant::now();
        let mut peak = 0;
        while t0.elapsed() < Duration::from_secs(seconds) {
            peak = peak.max(rss(pid));
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut stats = client(&url).await.stats(StatsRequest {}).await.unwrap().into_inner();
        let elapsed = t0.elapsed().as_secs_f64();
        done.store(true, Ordering::Relaxed);

        // No deadlock: every stream ends, each having got chunks through.
        let mut per_stream = Vec::new();
        for a in actors {
            let accepted = tokio::time::timeout(Duration::from_secs(60), a).await.expect("a stream hung").unwrap();
            per_stream.push(accepted.expect("an honest stream failed"));
        }
        learner_done.store(true, Ordering::Relaxed);
        let (pulled, worst_lag, hostile_seen) = tokio::time::timeout(Duration::from_secs(60), learner).await.expect("the learner hung").unwrap();
        peak = peak.max(rss(pid));
        stats.chunks_accepted = stats.chunks_accepted.max(1);
        let rate = stats.chunks_accepted as f64 / elapsed;
        eprintln!(
            "{STREAMS} streams x {elapsed:.0} s: {} chunks accepted ({rate:.0}/s, {:.1} MB/s in), {pulled} pulled, {} dropped as stale, worst lag {worst_lag}; \
             broker RSS idle {:.1} MB, peak {:.1} MB (bound {:.0} MB); per stream min {} max {}",
            stats.chunks_accepted,
            rate * chunk_bytes / 1e6,
            stats.chunks_stale,
            idle_rss as f64 / 1e6,
            peak as f64 / 1e6,
            (QUEUE_BYTES + 100_000_000) as f64 / 1e6,
            per_stream.iter().min().unwrap(),
            per_stream.iter().max().unwrap(),
        );
        assert!(peak <= QUEUE_BYTES + 100_000_000, "broker RSS {peak} B over the queue bound + 100 MB");
        assert!(per_stream.iter().all(|&n| n > 0), "a stream got nothing through: {per_stream:?}");
        assert!(worst_lag <= MAX_LAG, "a pulled chunk lagged {worst_lag} versions (cap {MAX_LAG})");
        assert!(stats.chunks_stale > 0, "a slow learner must see stale chunks dropped");
        assert_eq!(oversized.code(), tonic::Code::ResourceExhausted, "{oversized:?}");
        assert_eq!(malformed.code(), tonic::Code::InvalidArgument, "{malformed:?}");
        assert_eq!(hostile_seen, 0, "a hostile chunk reached the learner");
        assert_eq!(stats.rejected_by_reason.get("message:oversized"), Some(&1));
        assert_eq!(stats.rejected_by_reason.values().sum::<u64>(), 2, "{:?}", stats.rejected_by_reason);
    });
}
