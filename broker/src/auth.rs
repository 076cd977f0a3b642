//! Who may call what: the bearer-token table the broker's edge checks on every call
//! (`grpc::Edge` runs it before any service sees the request).
//!
//! Tokens are kept as sha256 digests and compared in constant time against every entry (no
//! early exit), so neither a token's bytes nor its position in the table leak through
//! timing. With no tokens the gate is open: every call passes.
use gallop_proto::security::{Access, Role, access};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

/// Why a call is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Denied {
    /// No token, a malformed header, or a token that is nobody's.
    #[error("{0}")]
    Unauthenticated(&'static str),
    /// A valid token whose role may not make this call.
    #[error("role {role} may not call {method}")]
    PermissionDenied {
        /// The caller's role.
        role: &'static str,
        /// The method's path.
        method: String,
    },
}

impl Denied {
    /// The counter this refusal goes to (`BrokerStats.denied_by_reason`, Prometheus).
    pub fn reason(&self) -> String {
        match self {
            Denied::Unauthenticated(_) => "unauthenticated".into(),
            Denied::PermissionDenied { role, method } => {
                format!("permission_denied:{role}:{}", method.rsplit('/').next().unwrap_or(method))
            }
        }
    }
}

/// The token table.
#[derive(Default)]
pub struct Gate {
    tokens: Vec<(Role, [u8; 32])>,
}

impl Gate {
    /// A gate over `(role, token)` pairs; empty means open.
    pub fn new(tokens: impl IntoIterator<Item = (Role, String)>) -> Self {
        Self {
            tokens: tokens
                .into_iter()
                .map(|(r, t)| (r, Sha256::digest(t.as_bytes()).into()))
                .collect(),
        }
    }

    /// Whether calls need a token.
    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    /// The role of the token in an `authorization` header value, if it is one of ours.
    fn role(&self, authorization: &[u8]) -> Option<Role> {
        let token = authorization.strip_prefix(b"Bearer ")?;
        let digest: [u8; 32] = Sha256::digest(token).into();
        let mut found = None;
        for (role, d) in &self.tokens {
            if bool::from(d.ct_eq(&digest)) {
                found = Some(*role);
            }
        }
        found
    }

    /// Admits a call to `path` with this `authorization` header (or none); returns the
    /// caller's role when it showed a token.
    pub fn check(&self, path: &str, authorization: Option<&[u8]>) -> Result<Option<Role>, Denied> {
        if !self.enabled() {
            return Ok(None);
        }
        let Access::Roles(allowed) = access(path) else { return Ok(None) };
        let header = authorization
            .ok_or(Denied::Unauthenticated("missing authorization: Bearer <token>"))?;
        let role = self.role(header).ok_or(Denied::Unauthenticated("unknown bearer token"))?;
        if allowed.contains(&role) {
            Ok(Some(role))
        } else {
            Err(Denied::PermissionDenied { role: role.name(), method: path.to_string() })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_map_to_roles_and_roles_to_methods() {
        let gate = Gate::new([
            (Role::Actor, "a-tok".into()),
            (Role::Admin, "adm".into()),
            (Role::Actor, "a-next".into()),
        ]);
        let ingest = "/gallop.v1.Trajectories/Ingest";
        assert_eq!(gate.check(ingest, Some(b"Bearer a-tok")), Ok(Some(Role::Actor)));
        assert_eq!(
            gate.check(ingest, Some(b"Bearer a-next")),
            Ok(Some(Role::Actor)),
            "a rotated token works alongside"
        );
        assert!(matches!(gate.check(ingest, None), Err(Denied::Unauthenticated(_))));
        assert!(
            matches!(gate.check(ingest, Some(b"a-tok")), Err(Denied::Unauthenticated(_))),
            "the Bearer scheme is required"
        );
        assert!(matches!(
            gate.check(ingest, Some(b"Bearer a-to")),
            Err(Denied::Unauthenticated(_))
        ));
        let e = gate.check(ingest, Some(b"Bearer adm")).unwrap_err();
        assert_eq!(e.reason(), "permission_denied:admin:Ingest");
        assert_eq!(gate.check("/grpc.health.v1.Health/Check", None), Ok(None));
        assert_eq!(Gate::default().check(ingest, None), Ok(None), "no tokens: open");
    }
}
