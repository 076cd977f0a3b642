//! `gallop certs` and `gallop keygen`: the credentials a secure cluster needs, made locally.
//!
//! `certs` writes a throw-away CA (its key is not kept: nothing more can be signed with it),
//! the broker's certificate and key for the given names plus localhost and 127.0.0.1, one
//! client certificate and key for mutual TLS (every actor may share it in a test cluster),
//! and one random bearer token per role (256 bits from the OS). `keygen` writes an ed25519
//! key pair for snapshot signing. Secret files are created owner-only (0600).
use anyhow::{Context, Result};
use gallop_proto::security::Role;
use gallop_proto::signing::{SigningKey, random_32};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// Writes `text` to `path` (write, fsync, rename); `secret` files get mode 0600.
fn write_file(path: &Path, text: &str, secret: bool) -> Result<PathBuf> {
    gallop_proto::durable::write_atomic(path, text.as_bytes())
        .with_context(|| format!("write {}", path.display()))?;
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
            .with_context(|| format!("chmod {}", path.display()))?;
    }
    #[cfg(not(unix))]
    let _ = secret;
    Ok(path.to_path_buf())
}

fn leaf(
    names: Vec<String>,
    cn: &str,
    usages: Vec<ExtendedKeyUsagePurpose>,
    issuer: &Issuer<'_, KeyPair>,
) -> Result<(String, String)> {
    let mut params = CertificateParams::new(names).context("certificate names")?;
    params.distinguished_name.push(DnType::CommonName, cn);
    params.use_authority_key_identifier_extension = true;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = usages;
    let key = KeyPair::generate()?;
    let cert = params.signed_by(&key, issuer)?;
    Ok((cert.pem(), key.serialize_pem()))
}

/// `gallop certs --out DIR --san NAME...`: the files written.
pub fn write(out: &Path, san: &[String]) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out.join("tokens"))
        .with_context(|| format!("create {}", out.display()))?;
    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.distinguished_name.push(DnType::CommonName, "Gallop test CA");
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca, ca_key);
    let mut names: Vec<String> = san.to_vec();
    for n in ["localhost", "127.0.0.1"] {
        if !names.iter().any(|s| s == n) {
            names.push(n.into());
        }
    }
    // The broker's certificate also serves as a client identity in single-node mode.
    let (broker_pem, broker_key) = leaf(
        names,
        "gallop broker",
        vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth],
        &issuer,
    )?;
    let (client_pem, client_key) = leaf(
        vec!["gallop-client".into()],
        "gallop client",
        vec![ExtendedKeyUsagePurpose::ClientAuth],
        &issuer,
    )?;
    let mut files = vec![
        write_file(&out.join("ca.pem"), &ca_cert.pem(), false)?,
        write_file(&out.join("broker.pem"), &broker_pem, false)?,
        write_file(&out.join("broker.key"), &broker_key, true)?,
        write_file(&out.join("client.pem"), &client_pem, false)?,
        write_file(&out.join("client.key"), &client_key, true)?,
    ];
    for role in Role::ALL {
        files.push(write_file(
            &out.join("tokens").join(format!("{}.token", role.name())),
            &format!("{}\n", hex::encode(random_32())),
            true,
        )?);
    }
    Ok(files)
}

/// `gallop keygen --out DIR --name NAME`: NAME.key (secret seed) and NAME.pub.
pub fn keygen(out: &Path, name: &str) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let (seed, public) = SigningKey::generate();
    let key = write_file(&out.join(format!("{name}.key")), &format!("{seed}\n"), true)?;
    let public = write_file(&out.join(format!("{name}.pub")), &format!("{public}\n"), false)?;
    Ok(vec![key, public])
}

/// The files `configs/cluster/secure.toml` reads, relative to the cluster's secrets folder.
pub fn cluster_files() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> =
        ["ca.pem", "broker.pem", "broker.key", "signing.key", "signing.pub"]
            .map(PathBuf::from)
            .into();
    files.extend(Role::ALL.iter().map(|r| Path::new("tokens").join(format!("{}.token", r.name()))));
    files
}

/// What `gallop cluster-secrets` found or did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClusterSecrets {
    /// Every file was there already (a given folder, or a restart).
    Present,
    /// This cluster's own folder was empty (or cut short on a first start): fresh ones were
    /// made.
    Made,
}

/// A cluster's credentials in `dir` before its services start (compose's `secrets` service).
/// `given`: the host folder the operator named (`GALLOP_SECRETS`), empty when `dir` is the
/// cluster's own volume. A given folder is only checked: a missing file is an error that
/// says how to make them. The cluster's own folder gets fresh random ones (a CA and the
/// broker's certificate for `broker`, one token per role, the signing key pair) unless it
/// holds the whole set: never fixed or checked-in credentials.
pub fn cluster_secrets(dir: &Path, given: &str) -> Result<ClusterSecrets> {
    let missing: Vec<String> = cluster_files()
        .into_iter()
        .filter(|f| !dir.join(f).is_file())
        .map(|f| f.display().to_string())
        .collect();
    if missing.is_empty() {
        return Ok(ClusterSecrets::Present);
    }
    if !given.is_empty() {
        anyhow::bail!(
            "GALLOP_SECRETS={given}: missing {}; make test credentials with `gallop certs --out \
             {given} && gallop keygen --out {given} && chmod -R a+rX {given}` (the containers \
             run as uid 10001), or leave GALLOP_SECRETS unset and the cluster makes its own on \
             its first start",
            missing.join(", ")
        );
    }
    // Nothing has used an incomplete set (no service starts before this one succeeds), so a
    // first start that was cut short is simply made again, whole.
    write(dir, &["broker".to_string()])?;
    keygen(dir, "signing")?;
    Ok(ClusterSecrets::Made)
}

/// `gallop cluster-secrets --dir DIR --given HOST_DIR`: checks or makes them, and says where
/// the admin token is.
pub fn cluster_secrets_command(dir: &Path, given: &str) -> Result<()> {
    let state = cluster_secrets(dir, given)?;
    let whose = if given.is_empty() {
        "this cluster's own (the `secrets` volume, read only by its containers)".to_string()
    } else {
        format!("{given} (GALLOP_SECRETS)")
    };
    match state {
        ClusterSecrets::Made => {
            eprintln!("gallop cluster-secrets: made fresh credentials, {whose}")
        }
        ClusterSecrets::Present => {
            eprintln!("gallop cluster-secrets: using the credentials in {whose}")
        }
    }
    if given.is_empty() {
        eprintln!(
            "gallop cluster-secrets: for host-side commands (gallop policies, promote, deploy), copy \
             the admin token and the CA out: docker cp \"$(docker-compose ps -q broker)\":{}/tokens/admin.token . \
             && docker cp \"$(docker-compose ps -q broker)\":{}/ca.pem .",
            dir.display(),
            dir.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cluster_makes_its_own_secrets_once_and_a_given_folder_is_only_checked() {
        let dir = tempfile::tempdir().unwrap();
        let own = dir.path().join("own");
        assert_eq!(cluster_secrets(&own, "").unwrap(), ClusterSecrets::Made);
        for f in cluster_files() {
            assert!(own.join(&f).is_file(), "{} not made", f.display());
        }
        // A restart keeps them.
        let ca = std::fs::read(own.join("ca.pem")).unwrap();
        assert_eq!(cluster_secrets(&own, "").unwrap(), ClusterSecrets::Present);
        assert_eq!(std::fs::read(own.join("ca.pem")).unwrap(), ca);
        // Two clusters never share credentials.
        let other = dir.path().join("other");
        cluster_secrets(&other, "").unwrap();
        assert_ne!(std::fs::read(other.join("ca.pem")).unwrap(), ca);
        // A first start cut short is made again, whole.
        std::fs::remove_file(own.join("tokens/admin.token")).unwrap();
        assert_eq!(cluster_secrets(&own, "").unwrap(), ClusterSecrets::Made);
        assert!(own.join("tokens/admin.token").is_file());
        // A given folder missing a file: an error naming it and the commands to run; nothing
        // is written there.
        std::fs::remove_file(own.join("signing.key")).unwrap();
        let e = cluster_secrets(&own, "/srv/secrets").unwrap_err().to_string();
        assert!(e.contains("signing.key") && e.contains("gallop keygen"), "{e}");
        assert!(!own.join("signing.key").exists());
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(other.join("broker.key")).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "a secret readable by others: {mode:o}");
        }
    }
}
