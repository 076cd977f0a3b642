//! The one way every Gallop process dials the broker.
//!
//! A cluster loses peers: a broker container is killed, a network is cut. Without HTTP/2
//! keep-alive a call on a dead connection waits forever (no RST ever comes back from a
//! vanished container), so every client channel pings every [`KEEPALIVE`] and gives the
//! connection up after [`KEEPALIVE_TIMEOUT`] without an answer. Channels are lazy: they
//! connect on the first call and reconnect (resolving the host name again, so a restarted
//! container at a new address is found) on the next call after a failure. Callers retry
//! calls that fail with a [`crate::code::retryable`] code.
//!
//! A [`Broker`] is the dial spec: the URL plus what `[security]` gives the caller's role (a
//! bearer token sent on every call, TLS for `https://`). Its [`Channel`] carries the token.
use std::time::Duration;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{ClientTlsConfig, Endpoint};

/// HTTP/2 ping interval of every client channel.
pub const KEEPALIVE: Duration = Duration::from_secs(5);
/// A ping unanswered this long closes the connection (its calls fail with UNAVAILABLE).
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest wait for a TCP connection.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Why a broker URL cannot be dialled.
#[derive(Debug, thiserror::Error)]
#[error("broker URL {url:?}: {reason}")]
pub struct BadUrl {
    /// The URL as given.
    pub url: String,
    /// What is wrong with it.
    pub reason: String,
}

/// The endpoint for `url` (`http://host:port`) with Gallop's connection settings.
pub fn endpoint(url: &str) -> Result<Endpoint, BadUrl> {
    let bad = |reason: String| BadUrl { url: url.to_string(), reason };
    let ep = Endpoint::from_shared(url.to_string()).map_err(|e| bad(e.to_string()))?;
    if !matches!(ep.uri().scheme_str(), Some("http" | "https")) || ep.uri().host().is_none() {
        return Err(bad("expected http://host:port".into()));
    }
    Ok(ep
        .connect_timeout(CONNECT_TIMEOUT)
        .http2_keep_alive_interval(KEEPALIVE)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .tcp_keepalive(Some(Duration::from_secs(10))))
}

/// Adds the caller's bearer token (if any) to every request.
#[derive(Clone, Debug, Default)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A channel to the broker that sends the caller's token: what every generated client
/// stub (`TrajectoriesClient<Channel>`, `PolicyFetchClient<Channel>`) runs on.
pub type Channel = tonic::codegen::InterceptedService<tonic::transport::Channel, Bearer>;

/// How to reach the broker: URL, bearer token, TLS. Built by
/// [`crate::security::SecurityConfig::broker`] for a role, or [`Broker::open`] for a broker
/// without auth (tests, single-node mode on loopback).
#[derive(Clone, Debug)]
pub struct Broker {
    /// `http://host:port` or `https://host:port`.
    pub url: String,
    bearer: Bearer,
    tls: Option<ClientTlsConfig>,
}

impl Broker {
    /// No token, TLS only if the URL asks for it (with the system's defaults: none here, so
    /// an `https://` URL needs [`Broker::with_tls`]).
    pub fn open(url: impl Into<String>) -> Self {
        Self { url: url.into(), bearer: Bearer::default(), tls: None }
    }

    /// Sends `token` as `authorization: Bearer <token>` on every call.
    pub fn with_token(mut self, token: &str) -> Result<Self, String> {
        let v = format!("Bearer {token}")
            .parse()
            .map_err(|_| "the token must be printable ASCII".to_string())?;
        self.bearer = Bearer(Some(v));
        Ok(self)
    }

    /// Dials with TLS (for `https://` URLs).
    pub fn with_tls(mut self, tls: ClientTlsConfig) -> Self {
        self.tls = Some(tls);
        self
    }

    /// The endpoint with Gallop's connection settings and TLS.
    pub fn endpoint(&self) -> Result<Endpoint, BadUrl> {
        let ep = endpoint(&self.url)?;
        match (&self.tls, ep.uri().scheme_str()) {
            (Some(tls), Some("https")) => ep
                .tls_config(tls.clone())
                .map_err(|e| BadUrl { url: self.url.clone(), reason: format!("tls: {e}") }),
            (None, Some("https")) => Err(BadUrl {
                url: self.url.clone(),
                reason: "https:// needs [security.tls] ca".into(),
            }),
            (Some(_), _) => Err(BadUrl {
                url: self.url.clone(),
                reason: "TLS is configured for this link: use https://".into(),
            }),
            (None, _) => Ok(ep),
        }
    }

    /// Wraps a connected transport channel so it carries the token.
    pub fn wrap(&self, channel: tonic::transport::Channel) -> Channel {
        tonic::codegen::InterceptedService::new(channel, self.bearer.clone())
    }

    /// A lazily connecting, self-reconnecting channel. Must be called inside a tokio runtime.
    pub fn channel(&self) -> Result<Channel, BadUrl> {
        Ok(self.wrap(self.endpoint()?.connect_lazy()))
    }

    /// A channel connected now (fails if the broker is not there).
    pub async fn connect(&self) -> Result<Channel, String> {
        let ch = self
            .endpoint()
            .map_err(|e| e.to_string())?
            .connect()
            .await
            .map_err(|e| format!("connect {}: {e}", self.url))?;
        Ok(self.wrap(ch))
    }
}

impl From<&str> for Broker {
    fn from(url: &str) -> Self {
        Broker::open(url)
    }
}

impl From<String> for Broker {
    fn from(url: String) -> Self {
        Broker::open(url)
    }
}

/// The delay before retry number `attempt` (0-based): 0.25 s doubling up to 4 s.
pub fn backoff(attempt: u32) -> Duration {
    Duration::from_millis(250u64 << attempt.min(4))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_checked_and_backoff_is_capped() {
        assert!(endpoint("http://broker:50051").is_ok());
        let e = endpoint("broker:50051").unwrap_err().to_string();
        assert!(e.contains("broker:50051"), "{e}");
        assert!(endpoint("not a url").is_err());
        assert_eq!(backoff(0), Duration::from_millis(250));
        assert_eq!(backoff(3), Duration::from_secs(2));
        assert_eq!(backoff(30), Duration::from_secs(4));
    }
}
