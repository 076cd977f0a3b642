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
