//! `[security]`: who may call the broker, how links are encrypted, which snapshot keys are
//! trusted. Every process reads the same section: the broker all of it, a client only its
//! own role's token, the TLS files it needs and the trusted keys.
//!
//! Secrets (tokens, the signing key) never sit in the config or on a command line: the
//! config names a file or an environment variable ([`Secret`]). With no token configured
//! the broker is open (single-node mode on loopback); with any, every RPC but health and
//! reflection needs a token of a role allowed to make it ([`access`]).
use crate::client::Broker;
use serde::{Deserialize, Serialize};

/// What a security setting got wrong; each names the key or the file.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A config key is wrong.
    #[error("security.{key}: {reason}")]
    Config {
        /// The key under `[security]`.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A file named by the config cannot be read or parsed.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

fn config_err(key: &str, reason: impl Into<String>) -> SecurityError {
    SecurityError::Config { key: key.into(), reason: reason.into() }
}

/// Reads a file named by `[security]`.
pub fn read_file(path: &str) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path)
        .map_err(|e| SecurityError::File { path: path.into(), reason: e.to_string() })
}

/// [`read_file`] for text files (tokens, key files).
pub fn read_text(path: &str) -> Result<String, SecurityError> {
    String::from_utf8(read_file(path)?)
        .map_err(|_| SecurityError::File { path: path.into(), reason: "not UTF-8 text".into() })
}

/// The roles a token can have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Actors: Ingest, and Get/Watch for the policy they run.
    Actor,
    /// The learner: Pull, Publish, Stats; Get/Watch and Promote for its promotion gate.
    Learner,
    /// Deploy agents: Get/Watch/List.
    Deploy,
    /// Operators: SetTag and Promote, and the read-only calls (Get, Watch, List, Stats).
    Admin,
}

impl Role {
    /// Every role, in config order.
    pub const ALL: [Role; 4] = [Role::Actor, Role::Learner, Role::Deploy, Role::Admin];

    /// The role's name in config and errors.
    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Deploy => "deploy",
            Role::Admin => "admin",
        }
    }
}

/// Who may call a gRPC method (its HTTP/2 path).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Anyone, token or not: health checks and (when served) reflection.
    Open,
    /// Holders of a token of one of these roles.
    Roles(&'static [Role]),
}

/// The access rule of every method the broker serves. A path it does not know needs a valid
/// token of any role (the server then answers UNIMPLEMENTED).
pub fn access(path: &str) -> Access {
    use Role::*;
    if path.starts_with("/grpc.health.v1.Health/") || path.starts_with("/grpc.reflection.") {
        return Access::Open;
    }
    Access::Roles(match path {
        "/gallop.v1.Trajectories/Ingest" => &[Actor],
        "/gallop.v1.Trajectories/Pull" | "/gallop.v1.Trajectories/Publish" => &[Learner],
        "/gallop.v1.Trajectories/Stats" => &[Learner, Admin],
        "/gallop.v1.PolicyFetch/Get" | "/gallop.v1.PolicyFetch/Watch" => {
            &[Actor, Learner, Deploy, Admin]
        }
        "/gallop.v1.PolicyFetch/List" => &[Deploy, Admin],
        "/gallop.v1.PolicyFetch/SetTag" => &[Admin],
        // The learner's automatic gate and an operator's `gallop promote`.
        "/gallop.v1.PolicyFetch/Promote" => &[Learner, Admin],
        _ => &Role::ALL,
    })
}

/// Where a secret comes from: exactly one of a file or an environment variable.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Secret {
    /// A file holding the secret (surrounding whitespace is ignored).
    pub file: String,
    /// An environment variable holding it.
    pub env: String,
}

impl Secret {
    /// The secret's non-empty lines (several tokens of one role let a rotation overlap);
    /// `key` names the setting in errors.
    pub fn lines(&self, key: &str) -> Result<Vec<String>, SecurityError> {
        let text = match (self.file.is_empty(), self.env.is_empty()) {
            (false, true) => read_text(&self.file)?,
            (true, false) => std::env::var(&self.env).map_err(|_| {
                config_err(key, format!("environment variable {} is not set", self.env))
            })?,
            _ => {
                return Err(config_err(key, "give exactly one of file = \"...\" or env = \"...\""));
            }
        };
        let lines: Vec<String> =
            text.lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect();
        if lines.is_empty() {
            return Err(config_err(key, "the secret is empty"));
        }
        Ok(lines)
    }
}

/// `[security.tokens]`: each role's bearer token(s).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Tokens {
    /// Actors' token.
    pub actor: Option<Secret>,
    /// The learner's token.
    pub learner: Option<Secret>,
    /// Deploy agents' token.
    pub deploy: Option<Secret>,
    /// Operators' token (`gallop tag`, `promote`, `policies`, `stats`).
    pub admin: Option<Secret>,
}

impl Tokens {
    /// The configured source of `role`'s token.
    pub fn get(&self, role: Role) -> Option<&Secret> {
        match role {
            Role::Actor => self.actor.as_ref(),
            Role::Learner => self.learner.as_ref(),
            Role::Deploy => self.deploy.as_ref(),
            Role::Admin => self.admin.as_ref(),
        }
    }

    /// Whether any role has a token (then the broker checks every call).
    pub fn any(&self) -> bool {
        Role::ALL.iter().any(|r| self.get(*r).is_some())
    }

    /// Every configured token with its role (the broker's table).
    pub fn load_all(&self) -> Result<Vec<(Role, String)>, SecurityError> {
        let mut out = Vec::new();
        for role in Role::ALL {
            if let Some(s) = self.get(role) {
                for t in s.lines(&format!("tokens.{}", role.name()))? {
                    out.push((role, t));
                }
            }
        }
        Ok(out)
    }
}

/// `[security.tls]`: TLS on every gRPC link. Clients use TLS for `https://` broker URLs.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    /// PEM CA certificate(s): clients verify the broker's certificate against them; with
    /// `require_client_cert` the broker verifies clients' certificates against them too.
    pub ca: String,
    /// The broker's PEM certificate chain (TLS is on at the broker when set).
    pub cert: String,
    /// The broker's PEM private key.
    pub key: String,
    /// A client's PEM certificate for mutual TLS (optional).
    pub client_cert: String,
    /// Its PEM private key.
    pub client_key: String,
    /// The broker refuses clients without a certificate signed by `ca`. Default false.
    pub require_client_cert: bool,
}

/// `[security.signing]`: snapshot signatures.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SigningConfig {
    /// The learner's ed25519 signing key (`gallop keygen`); when set, every snapshot it
    /// publishes is signed.
    pub key: Option<Secret>,
    /// Public key files (`gallop keygen`'s `.pub`) that actors and deploy agents trust;
    /// several allow a key rotation. When non-empty, unsigned or wrongly signed snapshots
    /// are refused.
    pub trusted: Vec<String>,
}

/// `[security]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    /// Bearer tokens per role.
    pub tokens: Tokens,
    /// TLS files.
    pub tls: TlsConfig,
    /// Snapshot signing and trust.
    pub signing: SigningConfig,
    /// Serve gRPC reflection (open, like health). Default true.
    pub reflection: bool,
}

impl Default for SecurityConfig {
    fn default() -> Self {
        Self {
            tokens: Tokens::default(),
            tls: TlsConfig::default(),
            signing: SigningConfig::default(),
            reflection: true,
        }
    }
}

impl SecurityConfig {
    /// How a process in `role` dials the broker at `url`: its token (if the config has one
    /// for the role) and, for `https://`, TLS with the configured CA and client identity.
    pub fn broker(&self, url: &str, role: Role) -> Result<Broker, SecurityError> {
        let mut b = Broker::open(url);
        if let Some(s) = self.tokens.get(role) {
            let key = format!("tokens.{}", role.name());
            let token = s.lines(&key)?.swap_remove(0);
            b = b.with_token(&token).map_err(|e| config_err(&key, e))?;
        }
        if url.starts_with("https://") {
            b = b.with_tls(self.client_tls()?);
        }
        Ok(b)
    }

    /// The client side of `[security.tls]`.
    pub fn client_tls(&self) -> Result<tonic::transport::ClientTlsConfig, SecurityError> {
        let t = &self.tls;
        if t.ca.is_empty() {
            return Err(config_err(
                "tls.ca",
                "an https:// broker URL needs the CA certificate that signed the broker's",
            ));
        }
        let mut cfg = tonic::transport::ClientTlsConfig::new().ca_certificate(
            tonic::transport::Certificate::from_pem(read_pem(&t.ca, "CERTIFICATE")?),
        );
        match (t.client_cert.is_empty(), t.client_key.is_empty()) {
            (true, true) => {}
            (false, false) => {
                cfg = cfg.identity(tonic::transport::Identity::from_pem(
                    read_pem(&t.client_cert, "CERTIFICATE")?,
                    read_pem(&t.client_key, "PRIVATE KEY")?,
                ))
            }
            _ => {
                return Err(config_err(
                    "tls.client_cert",
                    "give both client_cert and client_key, or neither",
                ));
            }
        }
        Ok(cfg)
    }

    /// The broker side of `[security.tls]`: `None` when TLS is off (no `cert`).
    pub fn server_tls(&self) -> Result<Option<tonic::transport::ServerTlsConfig>, SecurityError> {
        let t = &self.tls;
        if t.cert.is_empty() {
            if !t.key.is_empty() || t.require_client_cert {
                return Err(config_err(
                    "tls.cert",
                    "the broker's certificate is missing (key / require_client_cert need it)",
                ));
            }
            return Ok(None);
        }
        if t.key.is_empty() {
            return Err(config_err("tls.key", "the broker's certificate needs its private key"));
        }
        let mut cfg = tonic::transport::ServerTlsConfig::new().identity(
            tonic::transport::Identity::from_pem(
                read_pem(&t.cert, "CERTIFICATE")?,
                read_pem(&t.key, "PRIVATE KEY")?,
            ),
        );
        if t.require_client_cert {
            if t.ca.is_empty() {
                return Err(config_err(
                    "tls.ca",
                    "require_client_cert needs the CA that signs client certificates",
                ));
            }
            cfg = cfg.client_ca_root(tonic::transport::Certificate::from_pem(read_pem(
                &t.ca,
                "CERTIFICATE",
            )?));
        }
        Ok(Some(cfg))
    }
}

/// A PEM file's bytes, checked to hold a `kind` block (`CERTIFICATE`, `PRIVATE KEY`) so a
/// swapped file is named here rather than failing deep inside the TLS handshake.
fn read_pem(path: &str, kind: &str) -> Result<Vec<u8>, SecurityError> {
    let bytes = read_file(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let found = text.lines().any(|l| l.starts_with("-----BEGIN ") && l.contains(kind));
    if !found {
        return Err(SecurityError::File {
            path: path.into(),
            reason: format!("no PEM {kind} block"),
        });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_has_its_roles() {
        use Role::*;
        assert_eq!(access("/grpc.health.v1.Health/Check"), Access::Open);
        assert_eq!(
            access("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"),
            Access::Open
        );
        assert_eq!(access("/gallop.v1.Trajectories/Ingest"), Access::Roles(&[Actor]));
        assert_eq!(access("/gallop.v1.Trajectories/Publish"), Access::Roles(&[Learner]));
        assert_eq!(access("/gallop.v1.PolicyFetch/SetTag"), Access::Roles(&[Admin]));
        let Access::Roles(watch) = access("/gallop.v1.PolicyFetch/Watch") else { panic!() };
        assert!(watch.contains(&Actor) && watch.contains(&Deploy) && watch.contains(&Learner));
        assert_eq!(access("/gallop.v1.PolicyFetch/Promote"), Access::Roles(&[Learner, Admin]));
        let Access::Roles(list) = access("/gallop.v1.PolicyFetch/List") else { panic!() };
        assert!(!list.contains(&Actor) && !list.contains(&Learner));
        let Access::Roles(unknown) = access("/gallop.v1.PolicyFetch/Nope") else { panic!() };
        assert_eq!(unknown.len(), 4);
    }

    #[test]
    fn secrets_come_from_one_source_and_name_the_key() {
        let dir = std::env::temp_dir().join(format!("gallop-secret-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("t");
        std::fs::write(&f, "  abc\n\nnext\n").unwrap();
        let s = Secret { file: f.display().to_string(), env: String::new() };
        assert_eq!(s.lines("tokens.actor").unwrap(), ["abc", "next"]);
        let both = Secret { file: "x".into(), env: "Y".into() };
        assert!(
            both.lines("tokens.actor").unwrap_err().to_string().contains("security.tokens.actor")
        );
        let unset = Secret { file: String::new(), env: "GALLOP_TEST_UNSET_TOKEN_VAR".into() };
        assert!(
            unset
                .lines("tokens.deploy")
                .unwrap_err()
                .to_string()
                .contains("GALLOP_TEST_UNSET_TOKEN_VAR")
        );
        let missing = Secret { file: dir.join("none").display().to_string(), env: String::new() };
        assert!(missing.lines("tokens.admin").unwrap_err().to_string().contains("none"));
        std::fs::write(&f, "\n").unwrap();
        assert!(s.lines("tokens.actor").unwrap_err().to_string().contains("empty"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tls_settings_are_checked() {
        let mut c = SecurityConfig::default();
        assert!(c.server_tls().unwrap().is_none());
        assert!(
            c.broker("https://broker:50051", Role::Actor)
                .unwrap_err()
                .to_string()
                .contains("security.tls.ca")
        );
        c.tls.key = "k.pem".into();
        assert!(c.server_tls().unwrap_err().to_string().contains("security.tls.cert"));
        c.tls =
            TlsConfig { cert: "/nonexistent/c.pem".into(), key: "k".into(), ..Default::default() };
        assert!(c.server_tls().unwrap_err().to_string().contains("/nonexistent/c.pem"));
    }
}
