//! The one way every Gallop process dials the broker.
//!
//! A cluster loses peers: a broker container is killed, a network is cut. Without HTTP/2
//! keep-alive a call on a dead connection waits forever (no RST ever comes back from a
//! vanished container), so every client channel pings every [`KEEPALIVE`] and gives the
//! connection up after [`KEEPALIVE_TIMEOUT`] without an answer. Channels are lazy: they
//! connect on the first call and reconnect (resolving the host name again, so a restarted
//! container at a new address is found) on the next call after a failure. Callers retry
//! calls that fail with a [`crate::code::retryable`] code.
use std::time::Duration;
use tonic::transport::{Channel, Endpoint};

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

/// A lazily connecting, self-reconnecting channel to `url`. Must be called inside a tokio
/// runtime.
pub fn channel(url: &str) -> Result<Channel, BadUrl> {
    Ok(endpoint(url)?.connect_lazy())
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
