//! TLS for the farm's HTTP. The coordinator serves HTTPS when given a
//! certificate chain and its key (PEM files); workers and clients speak
//! HTTPS to an `https://` coordinator, trusting either one given CA
//! certificate file (a farm's own CA, or a self-signed certificate) or the
//! system's roots. One crypto provider for the whole process: ring
//! (reqwest's default, aws-lc, needs cmake to build).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{}: {why}", path.display())]
    File { path: PathBuf, why: String },
    #[error("TLS set-up: {0}")]
    Setup(String),
    /// A readable certificate file that a client trusting only it would
    /// refuse for the name asked ([`check_trusted_as`]).
    #[error("{}: {why}", path.display())]
    Untrusted { path: PathBuf, why: String },
}

fn file_error(path: &Path, why: impl Into<String>) -> TlsError {
    TlsError::File {
        path: path.to_path_buf(),
        why: why.into(),
    }
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|e| file_error(path, e.to_string()))
}

/// Makes ring the process's TLS crypto provider (reqwest and rustls take it
/// from there); calling it again does nothing.
pub fn install_provider() {
    // rustls deprecates ring's provider for its lack of post-quantum key
    // exchange; the one that has it, aws-lc, needs cmake and a C toolchain
    // to build, which this project's builds and images do not carry.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let _ = provider.install_default();
}

/// The certificates of a PEM file, at least one.
fn certificates(cert: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&read(cert)?)
        .collect::<Result<_, _>>()
        .map_err(|e| file_error(cert, format!("not PEM certificates: {e}")))?;
    if certs.is_empty() {
        return Err(file_error(cert, "no certificate in the file"));
    }
    Ok(certs)
}

/// The server side of TLS: `cert` holds the certificate chain, leaf first,
/// and `key` its private key (PKCS#8, PKCS#1 or SEC1), both PEM.
pub fn acceptor(cert: &Path, key: &Path) -> Result<tokio_rustls::TlsAcceptor, TlsError> {
    install_provider();
    let certs = certificates(cert)?;
    let key_der = PrivateKeyDer::from_pem_slice(&read(key)?)
        .map_err(|e| file_error(key, format!("no PEM private key: {e}")))?;
    let mut cfg = rustls::ServerConfig::builder()
        .with_no_client_auth()
        .with_single_cert(certs, key_der)
        .map_err(|e| match e {
            rustls::Error::InconsistentKeys(_) => TlsError::Setup(format!(
                "the private key in {} is not the key of the certificate in {}",
                key.display(),
                cert.display()
            )),
            e => TlsError::Setup(format!("{} with {}: {e}", cert.display(), key.display())),
        })?;
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(tokio_rustls::TlsAcceptor::from(Arc::new(cfg)))
}

/// Whether a client that trusts only the certificates in `cert` (as
/// [`client_builder`] with that file does: `serve`'s in-process workers)
/// accepts the chain in it, leaf first, for the host `name`, checked as
/// rustls checks a handshake (webpki: names, validity dates, a CA
/// certificate refused as a leaf). `serve` given a certificate its own
/// workers refused started, took jobs, and never rendered one, with a
/// warning every 30 s.
pub fn check_trusted_as(cert: &Path, name: &str) -> Result<(), TlsError> {
    use rustls::client::danger::ServerCertVerifier;
    install_provider();
    let certs = certificates(cert)?;
    let mut roots = rustls::RootCertStore::empty();
    for c in &certs {
        roots
            .add(c.clone())
            .map_err(|e| file_error(cert, format!("not a certificate to trust: {e}")))?;
    }
    let verifier = rustls::client::WebPkiServerVerifier::builder(Arc::new(roots))
        .build()
        .map_err(|e| TlsError::Setup(e.to_string()))?;
    let host = rustls::pki_types::ServerName::try_from(name.to_owned())
        .map_err(|e| TlsError::Setup(format!("`{name}`: {e}")))?;
    let (leaf, chain) = certs
        .split_first()
        .ok_or_else(|| file_error(cert, "no certificate"))?;
    verifier
        .verify_server_cert(leaf, chain, &host, &[], rustls::pki_types::UnixTime::now())
        .map(|_| ())
        .map_err(|e| TlsError::Untrusted {
            path: cert.to_path_buf(),
            why: format!("not trusted for `{name}` by itself: {e}"),
        })
}

/// How long a client keeps an idle connection for its next request.
pub const POOL_IDLE: std::time::Duration = std::time::Duration::from_secs(5);

/// An HTTP client builder that can speak HTTPS: trusting only the
/// certificates in `ca` (PEM) when given, else the system's roots.
pub fn client_builder(ca: Option<&Path>) -> Result<reqwest::ClientBuilder, TlsError> {
    install_provider();
    // Idle connections closed before the coordinator's idle timeout
    // (`--header-timeout-ms`, 10 s by default) closes them: a request sent
    // on one as it closes fails unanswered.
    let builder = reqwest::Client::builder().pool_idle_timeout(POOL_IDLE);
    let Some(ca) = ca else {
        return Ok(builder);
    };
    let certs = reqwest::Certificate::from_pem_bundle(&read(ca)?)
        .map_err(|e| file_error(ca, format!("not PEM certificates: {e}")))?;
    if certs.is_empty() {
        return Err(file_error(ca, "no certificate in the file"));
    }
    Ok(builder.tls_certs_only(certs))
}
