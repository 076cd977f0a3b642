//! Operator commands: small gRPC clients for health checks and for looking at a broker.
//!
//! - `gallop health URL`: a grpc.health.v1 check that exits 0 only on SERVING. Container
//!   images have no shell, so compose health checks and scripts call this.
//! - `gallop policies --broker URL [--verify]`: the registry's versions and tags, one JSON
//!   object per line; `--verify` fetches every version and checks its sha256 (a version
//!   retention dropped between the listing and its fetch is left out, not failed).
//! - `gallop stats --broker URL`: the broker's counters as JSON.
//! - `gallop tag --broker URL --tag T --version V`: points a tag at a version.
//!
//! Each dials as the `admin` role of the config's `[security]` (its token, its TLS files);
//! `health` needs no token.
use crate::config::ConfigArgs;
use anyhow::{Context, Result, bail};
use gallop_proto::MAX_MESSAGE_BYTES;
use gallop_proto::client::{Broker, Channel};
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{
    GetPolicyRequest, ListRequest, SetTagRequest, StatsRequest, get_policy_request,
};
use gallop_proto::security::Role;
use std::time::Duration;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// A connected channel, or an error naming the URL (operator commands fail fast).
pub(crate) async fn connect(broker: &Broker, timeout: Duration) -> Result<Channel> {
    let ep = broker.endpoint()?.connect_timeout(timeout).timeout(timeout);
    let ch = ep.connect().await.with_context(|| format!("{}: cannot connect", broker.url))?;
    Ok(broker.wrap(ch))
}

/// How an operator command dials: `--broker URL` with the config's admin token and TLS.
#[derive(Debug, Clone, clap::Args)]
pub struct AdminArgs {
    /// Broker URL.
    #[arg(long)]
    pub broker: String,
    #[command(flatten)]
    pub config: ConfigArgs,
}

impl AdminArgs {
    /// The broker, dialled as `admin`.
    pub fn dial(&self) -> Result<Broker> {
        Ok(self.config.load()?.security.broker(&self.broker, Role::Admin)?)
    }
}

/// `gallop health` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// Server URL, e.g. http://127.0.0.1:50051.
    pub url: String,
    /// Service to check ("" is the whole server), e.g. gallop.v1.Trajectories.
    #[arg(long, default_value = "")]
    pub service: String,
    /// Seconds before giving up.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
    #[command(flatten)]
    pub config: ConfigArgs,
}

impl HealthArgs {
    /// Checks the server; health is open, so it dials with the TLS settings and no token.
    pub async fn run(&self) -> Result<()> {
        let mut security = self.config.load()?.security;
        security.tokens = Default::default();
        let timeout = Duration::from_secs_f64(self.timeout_s);
        health(&security.broker(&self.url, Role::Admin)?, &self.service, timeout).await
    }
}

/// grpc.health.v1 `Check` of `service` ("" = the whole server): Ok only on SERVING.
pub async fn health(broker: &Broker, service: &str, timeout: Duration) -> Result<()> {
    let url = &broker.url;
    let mut client = HealthClient::new(connect(broker, timeout).await?);
    let reply = client
        .check(HealthCheckRequest { service: service.to_string() })
        .await
        .with_context(|| format!("{url}: health check of {service:?}"))?;
    let status = reply.into_inner().status();
    if status != ServingStatus::Serving {
        bail!("{url}: {service:?} is {}", status.as_str_name());
    }
    println!("{url}: SERVING");
    Ok(())
}

/// Prints every registry version as a JSON line; with `verify`, fetches each and checks
/// its digest (the broker re-reads the blob from disk for every Get).
pub async fn policies(broker: &Broker, verify: bool) -> Result<()> {
    let url = &broker.url;
    let ch = connect(broker, Duration::from_secs(10)).await?;
    let mut client = PolicyFetchClient::new(ch).max_decoding_message_size(MAX_MESSAGE_BYTES);
    let list = client
        .list(ListRequest {})
        .await
        .with_context(|| format!("{url}: List"))?
        .into_inner()
        .policies;
    let mut bad = 0;
    for info in &list {
        let mut line = serde_json::to_value(info)?;
        if verify {
            let got = client
                .get(GetPolicyRequest {
                    selector: Some(get_policy_request::Selector::Version(info.version)),
                })
                .await;
            let ok = match got {
                Ok(s) => {
                    let s = s.into_inner();
                    gallop_proto::snapshot::sha256_hex(&s.onnx) == info.sha256
                        && s.sha256 == info.sha256
                }
                Err(e)
                    if e.code() == tonic::Code::NotFound
                        && !still_listed(&mut client, info.version).await? =>
                {
                    // Retention dropped it since the List (a learner publishing meanwhile).
                    continue;
                }
                Err(e) => {
                    eprintln!("gallop policies: v{}: {}: {}", info.version, e.code(), e.message());
                    false
                }
            };
            bad += usize::from(!ok);
            line["verified"] = ok.into();
        }
        println!("{line}");
    }
    if bad > 0 {
        bail!("{url}: {bad} of {} versions failed verification", list.len());
    }
    Ok(())
}

/// Whether the registry lists `version` now.
async fn still_listed(client: &mut PolicyFetchClient<Channel>, version: u64) -> Result<bool> {
    Ok(client
        .list(ListRequest {})
        .await?
        .into_inner()
        .policies
        .iter()
        .any(|p| p.version == version))
}

/// Prints the broker's counters as one JSON object.
pub async fn stats(broker: &Broker) -> Result<()> {
    let url = &broker.url;
    let mut client = TrajectoriesClient::new(connect(broker, Duration::from_secs(10)).await?);
    let s =
        client.stats(StatsRequest {}).await.with_context(|| format!("{url}: Stats"))?.into_inner();
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}

/// Points `tag` at `version` and prints the version's info as JSON.
pub async fn tag(broker: &Broker, tag: &str, version: u64) -> Result<()> {
    let url = &broker.url;
    let mut client = PolicyFetchClient::new(connect(broker, Duration::from_secs(10)).await?);
    let info = client
        .set_tag(SetTagRequest { tag: tag.to_string(), version })
        .await
        .with_context(|| format!("{url}: SetTag {tag} -> v{version}"))?
        .into_inner();
    println!("{}", serde_json::to_string(&info)?);
    Ok(())
}
