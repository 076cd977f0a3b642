//! The secure broker over real gRPC and TLS, with credentials from `gallop certs` and
//! `gallop keygen`: every RPC checks its caller's role (and counts refusals), TLS refuses
//! clients that do not trust the broker's CA (and, with mutual TLS, clients without a
//! certificate), and the deploy agent's intake refuses unsigned, wrongly signed and
//! tampered snapshots while keeping the one it has.
use crate::common;

use crate::common::{gallop, standing_onnx};
use gallop_proto::client::Broker;
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{
    GetPolicyRequest, ListRequest, PolicySnapshot, PromoteRequest, PullRequest, SetTagRequest,
    StatsRequest, WatchRequest, get_policy_request,
};
use gallop_proto::security::{Role, Secret, SecurityConfig, SigningConfig, TlsConfig, Tokens};
use gallop_proto::signing::{SigningKey, Trust};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;
use tonic::Code;

/// `gallop certs` and `gallop keygen` into `dir`.
fn credentials(dir: &Path) {
    for args in [vec!["certs", "--out"], vec!["keygen", "--out"]] {
        let out = gallop().args(&args).arg(dir).output().unwrap();
        assert!(out.status.success(), "gallop {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
}

fn file(dir: &Path, name: &str) -> String {
    dir.join(name).display().to_string()
}

/// `[security]` over the files in `dir`: every role's token, TLS, the signing key pinned.
fn security(dir: &Path, mutual: bool) -> SecurityConfig {
    let token = |r: &str| {
        Some(Secret { file: file(dir, &format!("tokens/{r}.token")), env: String::new() })
    };
    SecurityConfig {
        tokens: Tokens {
            actor: token("actor"),
            learner: token("learner"),
            deploy: token("deploy"),
            admin: token("admin"),
        },
        tls: TlsConfig {
            ca: file(dir, "ca.pem"),
            cert: file(dir, "broker.pem"),
            key: file(dir, "broker.key"),
            client_cert: if mutual { file(dir, "client.pem") } else { String::new() },
            client_key: if mutual { file(dir, "client.key") } else { String::new() },
            require_client_cert: mutual,
        },
        signing: SigningConfig {
            key: Some(Secret { file: file(dir, "signing.key"), env: String::new() }),
            trusted: vec![file(dir, "signing.pub")],
        },
        reflection: true,
    }
}

struct Running {
    url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    _registry: tempfile::TempDir,
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

async fn start(sec: &SecurityConfig) -> Running {
    let registry = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("https://localhost:{}", listener.local_addr().unwrap().port());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (sec, reg) = (sec.clone(), registry.path().to_path_buf());
    tokio::spawn(async move {
        gallop_broker::server::run(listener, Default::default(), &sec, &reg, |_| {}, async {
            let _ = rx.await;
        })
        .await
        .unwrap()
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    Running { url, stop: Some(tx), _registry: registry }
}

/// The code every broker method answers `broker` with (Ok for a call that went through).
async fn call_all(broker: &Broker) -> Vec<(&'static str, Code)> {
    let ch = broker.channel().unwrap();
    let mut t = TrajectoriesClient::new(ch.clone());
    let mut f = PolicyFetchClient::new(ch);
    let code = |r: Result<(), tonic::Status>| r.map(|_| Code::Ok).unwrap_or_else(|s| s.code());
    vec![
        (
            "Ingest",
            code(
                t.ingest(futures::stream::empty::<gallop_proto::pb::TrajectoryChunk>())
                    .await
                    .map(drop),
            ),
        ),
        ("Pull", code(t.pull(PullRequest { count: 0, min_policy_version: 0 }).await.map(drop))),
        ("Publish", code(t.publish(PolicySnapshot::default()).await.map(drop))),
        ("Stats", code(t.stats(StatsRequest {}).await.map(drop))),
        (
            "Get",
            code(
                f.get(GetPolicyRequest {
                    selector: Some(get_policy_request::Selector::Version(999)),
                })
                .await
                .map(drop),
            ),
        ),
        (
            "Watch",
            code(f.watch(WatchRequest { tag: "none".into(), after_version: 0 }).await.map(drop)),
        ),
        ("List", code(f.list(ListRequest {}).await.map(drop))),
        (
            "SetTag",
            code(f.set_tag(SetTagRequest { tag: "robot".into(), version: 999 }).await.map(drop)),
        ),
        (
            "Promote",
            code(f.promote(PromoteRequest { version: 999, ..Default::default() }).await.map(drop)),
        ),
    ]
}

#[test]
fn every_call_needs_a_token_of_a_role_allowed_to_make_it() {
    let dir = tempfile::tempdir().unwrap();
    credentials(dir.path());
    let sec = security(dir.path(), false);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let b = start(&sec).await;
        // Who may do what (the table; operators also read: Get, Watch, List, Stats;
        // the learner's promotion gate reads snapshots and promotes).
        let allowed: [(Role, &[&str]); 4] = [
            (Role::Actor, &["Ingest", "Get", "Watch"]),
            (Role::Learner, &["Pull", "Publish", "Stats", "Get", "Watch", "Promote"]),
            (Role::Deploy, &["Get", "Watch", "List"]),
            (Role::Admin, &["SetTag", "Promote", "Get", "Watch", "List", "Stats"]),
        ];
        let mut refused = 0u64;
        for (role, methods) in allowed {
            for (method, code) in call_all(&sec.broker(&b.url, role).unwrap()).await {
                if methods.contains(&method) {
                    assert!(
                        !matches!(code, Code::Unauthenticated | Code::PermissionDenied),
                        "{role:?} {method}: {code:?}"
                    );
                } else {
                    assert_eq!(code, Code::PermissionDenied, "{role:?} {method}");
                    refused += 1;
                }
            }
        }
        let mut anonymous = SecurityConfig { tokens: Tokens::default(), ..sec.clone() };
        for (method, code) in call_all(&anonymous.broker(&b.url, Role::Admin).unwrap()).await {
            assert_eq!(code, Code::Unauthenticated, "no token: {method}");
            refused += 1;
        }
        let forged = dir.path().join("forged.token");
        std::fs::write(&forged, "0".repeat(64)).unwrap();
        anonymous.tokens.admin =
            Some(Secret { file: forged.display().to_string(), env: String::new() });
        for (method, code) in call_all(&anonymous.broker(&b.url, Role::Admin).unwrap()).await {
            assert_eq!(code, Code::Unauthenticated, "unknown token: {method}");
            refused += 1;
        }
        // Health stays open, over TLS, with no token.
        let out = gallop()
            .args(["health", &b.url, "--config"])
            .arg(write_config(dir.path(), &sec))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        // Every refusal is counted by reason.
        let mut t =
            TrajectoriesClient::new(sec.broker(&b.url, Role::Learner).unwrap().channel().unwrap());
        let stats = t.stats(StatsRequest {}).await.unwrap().into_inner();
        assert_eq!(
            stats.denied_by_reason.values().sum::<u64>(),
            refused,
            "{:?}",
            stats.denied_by_reason
        );
        assert_eq!(stats.denied_by_reason["unauthenticated"], 18);
        assert_eq!(stats.denied_by_reason["permission_denied:deploy:Promote"], 1);
        assert_eq!(stats.denied_by_reason["permission_denied:actor:Publish"], 1);
        eprintln!("refused {refused} calls: {:?}", stats.denied_by_reason);
    });
}

/// `sec` as a config file the binary reads (`gallop health --config`).
fn write_config(dir: &Path, sec: &SecurityConfig) -> std::path::PathBuf {
    #[derive(serde::Serialize)]
    struct File<'a> {
        security: &'a SecurityConfig,
    }
    let p = dir.join("security.toml");
    std::fs::write(&p, toml::to_string(&File { security: sec }).unwrap()).unwrap();
    p
}

#[test]
fn tls_refuses_plaintext_other_cas_and_with_mutual_tls_clients_without_a_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let other = tempfile::tempdir().unwrap();
    credentials(dir.path());
    credentials(other.path());
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let sec = security(dir.path(), true);
        let b = start(&sec).await;
        let stats = |broker: Broker| async move {
            let ch = tokio::time::timeout(Duration::from_secs(10), broker.connect())
                .await
                .expect("no hang")?;
            TrajectoriesClient::new(ch)
                .stats(StatsRequest {})
                .await
                .map(drop)
                .map_err(|s| s.to_string())
        };
        stats(sec.broker(&b.url, Role::Learner).unwrap())
            .await
            .expect("mutual TLS with the client certificate works");
        let no_cert = SecurityConfig {
            tls: TlsConfig {
                client_cert: String::new(),
                client_key: String::new(),
                ..sec.tls.clone()
            },
            ..sec.clone()
        };
        assert!(
            stats(no_cert.broker(&b.url, Role::Learner).unwrap()).await.is_err(),
            "no client certificate"
        );
        let foreign = security(other.path(), true);
        let wrong_ca = SecurityConfig {
            tls: TlsConfig { ca: foreign.tls.ca.clone(), ..sec.tls.clone() },
            ..sec.clone()
        };
        assert!(
            stats(wrong_ca.broker(&b.url, Role::Learner).unwrap()).await.is_err(),
            "a broker certificate from another CA"
        );
        let foreign_client = SecurityConfig {
            tls: TlsConfig {
                client_cert: foreign.tls.client_cert.clone(),
                client_key: foreign.tls.client_key.clone(),
                ..sec.tls.clone()
            },
            ..sec.clone()
        };
        assert!(
            stats(foreign_client.broker(&b.url, Role::Learner).unwrap()).await.is_err(),
            "a client certificate from another CA"
        );
        let plain = b.url.replace("https://", "http://");
        assert!(stats(Broker::open(plain)).await.is_err(), "plaintext to a TLS broker");
    });
}

#[test]
fn the_intake_refuses_unsigned_foreign_and_tampered_snapshots_and_keeps_its_policy() {
    let dir = tempfile::tempdir().unwrap();
    credentials(dir.path());
    let sec = security(dir.path(), false);
    let key = SigningKey::from_hex(
        &std::fs::read_to_string(dir.path().join("signing.key")).unwrap(),
        "signing.key",
    )
    .unwrap();
    let foreign = SigningKey::from_hex(&SigningKey::generate().0, "foreign").unwrap();
    let trust = Trust::load(&sec.signing.trusted).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let b = rt.block_on(start(&sec));
    let learner = sec.broker(&b.url, Role::Learner).unwrap();
    let admin = sec.broker(&b.url, Role::Admin).unwrap();
    let onnx = standing_onnx();
    // Publishes `snap` and points the robot's tag at it.
    let publish_tagged = |snap: PolicySnapshot| {
        let (learner, admin) = (learner.clone(), admin.clone());
        rt.block_on(async move {
            let mut t = TrajectoriesClient::new(learner.channel().unwrap())
                .max_encoding_message_size(64 << 20);
            let v = t.publish(snap).await.unwrap().into_inner().version;
            let mut f = PolicyFetchClient::new(admin.channel().unwrap());
            f.set_tag(SetTagRequest { tag: "robot".into(), version: v }).await.unwrap();
            v
        })
    };
    let snap = |iteration: u64, signer: Option<&SigningKey>| {
        let mut s = PolicySnapshot {
            sha256: gallop_proto::snapshot::sha256_hex(&onnx),
            onnx: onnx.clone(),
            iteration,
            ..Default::default()
        };
        if let Some(k) = signer {
            k.sign(&mut s);
        }
        s
    };
    let v1 = publish_tagged(snap(1, Some(&key)));
    let (tx, rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let deploy = sec.broker(&b.url, Role::Deploy).unwrap();
    let (s2, t2) = (stop.clone(), trust.clone());
    let watcher = std::thread::spawn(move || {
        gallop_deploy::fetch::watch(deploy, "robot".into(), t2, tx, s2, Duration::from_millis(200))
    });
    let (got, _) = rx.recv_timeout(Duration::from_secs(20)).expect("the signed snapshot arrives");
    assert_eq!(got, v1);
    // Unsigned, signed by an untrusted key, and a signed one whose iteration was changed.
    let mut tampered = snap(3, Some(&key));
    tampered.iteration = 4;
    for (what, s) in [
        ("unsigned", snap(2, None)),
        ("foreign key", snap(5, Some(&foreign))),
        ("tampered", tampered),
    ] {
        let v = publish_tagged(s.clone());
        assert!(
            rx.recv_timeout(Duration::from_millis(1500)).is_err(),
            "{what} v{v} must not reach the agent"
        );
        let mut got = s;
        got.version = v;
        // The actors' intake is the same check.
        assert!(gallop_deploy::fetch::verify(&got, &trust, 1).is_err(), "{what}");
    }
    let v6 = publish_tagged(snap(6, Some(&key)));
    let (got, _) =
        rx.recv_timeout(Duration::from_secs(20)).expect("the next signed snapshot arrives");
    assert_eq!(got, v6, "the agent kept v{v1} until a trusted one came");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    watcher.join().unwrap();
    // The registry shows who signed what.
    let list = rt.block_on(async {
        PolicyFetchClient::new(admin.channel().unwrap())
            .list(ListRequest {})
            .await
            .unwrap()
            .into_inner()
            .policies
    });
    let ids: Vec<&str> = list.iter().map(|p| p.key_id.as_str()).collect();
    assert_eq!(ids, [key.id(), "", foreign.id(), key.id(), key.id()]);
}

/// `[promotion]` settings as a config layer.
fn promotion(dir: &Path, name: &str, body: &str) -> std::path::PathBuf {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, format!("[promotion]\n{body}\n")).unwrap();
    p
}

#[test]
fn promoted_moves_only_after_an_evaluation_that_beats_it() {
    let dir = tempfile::tempdir().unwrap();
    credentials(dir.path());
    let sec = security(dir.path(), false);
    let sec_file = write_config(dir.path(), &sec);
    let key = SigningKey::from_hex(
        &std::fs::read_to_string(dir.path().join("signing.key")).unwrap(),
        "signing.key",
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let b = rt.block_on(start(&sec));
    let learner = sec.broker(&b.url, Role::Learner).unwrap();
    let admin = sec.broker(&b.url, Role::Admin).unwrap();
    let onnx = standing_onnx();
    let publish = |iteration: u64, signed: bool| {
        let mut s = PolicySnapshot {
            sha256: gallop_proto::snapshot::sha256_hex(&onnx),
            onnx: onnx.clone(),
            iteration,
            ..Default::default()
        };
        if signed {
            key.sign(&mut s);
        }
        let learner = learner.clone();
        rt.block_on(async move {
            TrajectoriesClient::new(learner.channel().unwrap())
                .max_encoding_message_size(64 << 20)
                .publish(s)
                .await
                .unwrap()
                .into_inner()
                .version
        })
    };
    // `gallop promote` as an operator: the tiny task, the secure config, then `layer`.
    let promote = |args: &[&str], layer: &Path| {
        let out = gallop()
            .args(["promote", "--broker", &b.url])
            .args(args)
            .arg("--config")
            .arg(common::tiny_config())
            .arg("--config")
            .arg(&sec_file)
            .arg("--config")
            .arg(layer)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let promoted = || {
        let admin = admin.clone();
        rt.block_on(async move {
            let mut f = PolicyFetchClient::new(admin.channel().unwrap());
            f.get(GetPolicyRequest {
                selector: Some(get_policy_request::Selector::Tag("promoted".into())),
            })
            .await
            .map(|r| r.into_inner().version)
            .map_err(|s| s.code())
        })
    };
    let out_of_reach = promotion(dir.path(), "strict", "min_score = 2.0"); // a fraction of the maximum is at most 1
    let open = promotion(dir.path(), "open", "min_score = -1.0\nmargin = 0.0");
    let v1 = publish(1, true);
    // No shortcut: SetTag cannot move `promoted`.
    let set = rt.block_on(async {
        PolicyFetchClient::new(admin.channel().unwrap())
            .set_tag(SetTagRequest { tag: "promoted".into(), version: v1 })
            .await
    });
    assert_eq!(set.unwrap_err().code(), Code::FailedPrecondition);
    // Below the floor: refused, nothing promoted.
    let (ok, _, err) = promote(&["--version", &v1.to_string()], &out_of_reach);
    assert!(!ok && err.contains("min_score"), "{err}");
    assert_eq!(promoted(), Err(Code::NotFound));
    // The first promotion has nothing to beat.
    let (ok, out, err) = promote(&["--version", &v1.to_string(), "--reason", "first walk"], &open);
    assert!(ok, "{err}");
    let o: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(o["promoted"], true, "{out}");
    assert_eq!(promoted(), Ok(v1));
    // The same policy again (a later version of the same bytes) ties: it does not beat it.
    let v2 = publish(2, true);
    let (ok, _, err) = promote(&["--version", &v2.to_string()], &open);
    assert!(!ok && err.contains("not above"), "{err}");
    // An unsigned snapshot never gets that far: refused at the intake check.
    let v3 = publish(3, false);
    let (ok, _, err) = promote(&["--version", &v3.to_string()], &open);
    assert!(!ok && err.contains("refused at intake"), "{err}");
    assert_eq!(promoted(), Ok(v1));
    // An operator's rollback skips the evaluation, says why, and is recorded as forced.
    let (ok, _, err) = promote(&["--version", &v2.to_string(), "--force"], &open);
    assert!(!ok && err.contains("--reason"), "{err}");
    let (ok, _, err) =
        promote(&["--version", &v2.to_string(), "--force", "--reason", "rollback drill"], &open);
    assert!(ok, "{err}");
    assert_eq!(promoted(), Ok(v2));
    // List shows who promoted what, with which score and why.
    let list = rt.block_on(async {
        PolicyFetchClient::new(admin.channel().unwrap())
            .list(ListRequest {})
            .await
            .unwrap()
            .into_inner()
    });
    let moves: Vec<(u64, u64, &str, bool)> =
        list.promotions.iter().map(|p| (p.previous, p.version, p.by.as_str(), p.forced)).collect();
    assert_eq!(moves, [(0, v1, "admin", false), (v1, v2, "admin", true)]);
    let first = &list.promotions[0];
    assert!(
        first.metric.contains("tracking_lin_vel")
            && first.score.is_finite()
            && first.reason.contains("first walk"),
        "{first:?}"
    );
    let info = |v: u64| list.policies.iter().find(|p| p.version == v).unwrap().promotion.clone();
    assert_eq!(info(v2).unwrap().reason, "rollback drill");
    assert_eq!(info(v1).unwrap().version, v1);
    assert!(info(v3).is_none());
}

#[test]
fn the_learner_promotes_on_its_own_when_an_evaluation_passes() {
    // Single-node training with every role's token and TLS: the learner's gate evaluates
    // every 5 iterations and promotes as the `learner` role.
    let dir = tempfile::tempdir().unwrap();
    credentials(dir.path());
    let sec_file = write_config(dir.path(), &security(dir.path(), false));
    let gate = promotion(dir.path(), "gate", "every = 5\nmin_score = -1.0\nmargin = 0.0");
    let run = dir.path().join("run");
    let out = gallop()
        .args(["train", "--iterations", "30", "--config"])
        .arg(common::tiny_config())
        .arg("--config")
        .arg(&sec_file)
        .arg("--config")
        .arg(&gate)
        .arg("--run-dir")
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log = std::fs::read_to_string(run.join("promotions.jsonl")).unwrap_or_default();
    let outcomes: Vec<serde_json::Value> =
        log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(!outcomes.is_empty(), "no evaluation in 30 iterations");
    assert_eq!(outcomes[0]["promoted"], true, "the first evaluation has nothing to beat: {log}");
    assert!(outcomes[0]["iteration"].as_u64().unwrap() >= 5, "{log}");
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("registry/index.json")).unwrap()).unwrap();
    let moves = index["promotions"].as_array().unwrap();
    assert_eq!(moves.len(), outcomes.iter().filter(|o| o["promoted"] == true).count());
    assert!(moves.iter().all(|m| m["by"] == "learner"), "{moves:?}");
    assert_eq!(index["tags"]["promoted"], moves.last().unwrap()["version"]);
}

#[test]
fn credentials_are_written_owner_only() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    credentials(dir.path());
    for f in ["broker.key", "client.key", "signing.key", "tokens/actor.token", "tokens/admin.token"]
    {
        let mode = std::fs::metadata(dir.path().join(f)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "{f}");
    }
    let tokens: std::collections::BTreeSet<String> = Role::ALL
        .iter()
        .map(|r| {
            std::fs::read_to_string(dir.path().join(format!("tokens/{}.token", r.name()))).unwrap()
        })
        .collect();
    assert_eq!(tokens.len(), 4, "one distinct token per role");
    let public = std::fs::read_to_string(dir.path().join("signing.pub")).unwrap();
    let key = SigningKey::from_hex(
        &std::fs::read_to_string(dir.path().join("signing.key")).unwrap(),
        "signing.key",
    )
    .unwrap();
    assert_eq!(key.public_hex(), public.trim());
}
