//! A UDP peer given as `host:port`: an IP address is used as it is; a host name (a compose
//! service, a Kubernetes Service) is resolved again every [`REFRESH`], so a peer restarted
//! at a new address is found without a DNS lookup on every datagram of a 1 kHz loop.
use std::net::{SocketAddr, ToSocketAddrs};
use std::time::{Duration, Instant};

/// How often a host name is resolved again.
pub const REFRESH: Duration = Duration::from_secs(2);

/// Where datagrams for one peer go.
#[derive(Debug)]
pub struct Peer {
    name: String,
    addr: Option<SocketAddr>,
    fixed: bool,
    resolved_at: Option<Instant>,
}

impl Peer {
    /// A peer at `name` (`ip:port` or `host:port`). A host name that does not resolve yet is
    /// not an error (its container may not be up); a malformed one is.
    pub fn new(name: &str) -> std::io::Result<Self> {
        if let Ok(a) = name.parse::<SocketAddr>() {
            return Ok(Self { name: name.into(), addr: Some(a), fixed: true, resolved_at: None });
        }
        match name.rsplit_once(':') {
            Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => {}
            _ => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!("{name:?}: expected host:port"),
                ));
            }
        }
        let mut p = Self { name: name.into(), addr: None, fixed: false, resolved_at: None };
        p.refresh(Instant::now());
        Ok(p)
    }

    fn refresh(&mut self, now: Instant) {
        self.resolved_at = Some(now);
        // An IPv4 address first (the UDP socket is bound on 0.0.0.0), else whatever resolves.
        let addrs: Vec<SocketAddr> =
            self.name.to_socket_addrs().map(|it| it.collect()).unwrap_or_default();
        match addrs.iter().find(|a| a.is_ipv4()).or(addrs.first()).copied() {
            Some(a) => {
                if self.addr != Some(a) {
                    tracing::info!("peer {} is at {a}", self.name);
                }
                self.addr = Some(a);
            }
            None => {
                if self.addr.is_some() {
                    tracing::warn!("peer {} no longer resolves", self.name);
                }
                self.addr = None;
            }
        }
    }

    /// The address to send to now (None while a host name does not resolve).
    pub fn addr(&mut self) -> Option<SocketAddr> {
        let now = Instant::now();
        if !self.fixed && self.resolved_at.is_none_or(|t| now - t >= REFRESH) {
            self.refresh(now);
        }
        self.addr
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_names_and_bad_input() {
        let mut p = Peer::new("127.0.0.1:43893").unwrap();
        assert_eq!(p.addr(), Some("127.0.0.1:43893".parse().unwrap()));
        let mut p = Peer::new("localhost:43897").unwrap();
        assert_eq!(p.addr().map(|a| a.port()), Some(43897));
        assert!(Peer::new("no-port").is_err());
        assert!(Peer::new("host:notaport").is_err());
        // An unknown name is not an error: its container may come up later.
        let mut p = Peer::new("no-such-host.invalid:1").unwrap();
        assert_eq!(p.addr(), None);
    }
}
