//! TLS for every listener, with rustls (and its `ring` provider).
//!
//! `--tls-cert` (a PEM certificate chain) and `--tls-key` (a PEM private
//! key) turn TLS on for gRPC, HTTP and the openpi WebSocket together; then
//! no port speaks plaintext. HTTP offers HTTP/2 and HTTP/1.1 by ALPN, gRPC
//! HTTP/2, and the openpi port HTTP/1.1 (WebSocket upgrades). A handshake
//! that does not finish within [`HANDSHAKE_TIMEOUT`] is dropped, so a slow
//! client cannot hold a connection slot open before it is authenticated.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// Longest a TLS handshake may take.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Why the certificate or key cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be read or parsed.
    #[error("{what} {path}: {message}")]
    Pem {
        /// `--tls-cert` or `--tls-key`.
        what: &'static str,
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// rustls refused the pair (e.g. the key does not match the certificate).
    #[error("the TLS certificate and key cannot be used together: {0}")]
    Config(#[from] rustls::Error),
}

/// The certificate chain and key, read once at start-up.
#[derive(Clone)]
pub struct TlsIdentity {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    chain: Vec<CertificateDer<'static>>,
    key: Arc<PrivateKeyDer<'static>>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("certificates", &self.chain.len())
            .finish_non_exhaustive()
    }
}

fn pem_err(what: &'static str, path: &Path, message: impl ToString) -> TlsError {
    TlsError::Pem {
        what,
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

impl TlsIdentity {
    /// Reads and checks `cert` and `key` (PEM). A key that does not match the
    /// certificate is an error here, not at the first handshake.
    pub fn load(cert: &Path, key: &Path) -> Result<TlsIdentity, TlsError> {
        let cert_pem = std::fs::read(cert).map_err(|e| pem_err("--tls-cert", cert, e))?;
        let key_pem = std::fs::read(key).map_err(|e| pem_err("--tls-key", key, e))?;
        let chain = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| pem_err("--tls-cert", cert, e))?;
        if chain.is_empty() {
            return Err(pem_err("--tls-cert", cert, "no CERTIFICATE block found"));
        }
        let key_der = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| {
            pem_err(
                "--tls-key",
                key,
                format!("{e} (expected a PKCS#8, PKCS#1 or SEC1 PRIVATE KEY block)"),
            )
        })?;
        let id = TlsIdentity {
            cert_pem,
            key_pem,
            chain,
            key: Arc::new(key_der),
        };
        id.server_config(&[])?;
        Ok(id)
    }

    /// Loads the pair named by the flags, if both are set.
    pub fn from_flags(
        cert: &Option<PathBuf>,
        key: &Option<PathBuf>,
    ) -> Result<Option<TlsIdentity>, TlsError> {
        match (cert, key) {
            (Some(c), Some(k)) => Self::load(c, k).map(Some),
            _ => Ok(None),
        }
    }

    /// A rustls server config offering `alpn` protocols.
    pub fn server_config(&self, alpn: &[&[u8]]) -> Result<Arc<rustls::ServerConfig>, TlsError> {
        // ring, the provider tonic's `tls-ring` uses too: one crypto library,
        // and no C toolchain beyond what ring needs. rustls marks it
        // deprecated because ring offers no post-quantum key exchange.
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let mut cfg = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(self.chain.clone(), self.key.clone_key())?;
        cfg.alpn_protocols = alpn.iter().map(|p| p.to_vec()).collect();
        // No TLS 1.3 session tickets. rustls sends them right after the
        // handshake, while a Python websockets client (openpi-client) has
        // one thread reading the socket and another writing its upgrade
        // request: CPython's SSLSocket does not make that safe, and 9 of
        // 4300 such connections lost their request and timed out after 10 s
        // (none of 6000 without tickets; docs/security.md, TLS). Robots hold
        // long-lived connections, so the resumption tickets offer saves
        // little.
        cfg.send_tls13_tickets = 0;
        Ok(Arc::new(cfg))
    }

    /// The config of the HTTP port: HTTP/2 and HTTP/1.1.
    pub fn http(&self) -> Result<axum_server::tls_rustls::RustlsConfig, TlsError> {
        Ok(axum_server::tls_rustls::RustlsConfig::from_config(
            self.server_config(&[b"h2", b"http/1.1"])?,
        ))
    }

    /// The config of the openpi port: HTTP/1.1, for WebSocket upgrades.
    pub fn websocket(&self) -> Result<axum_server::tls_rustls::RustlsConfig, TlsError> {
        Ok(axum_server::tls_rustls::RustlsConfig::from_config(
            self.server_config(&[b"http/1.1"])?,
        ))
    }

    /// The config of the gRPC port.
    pub fn grpc(&self) -> tonic::transport::ServerTlsConfig {
        tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(
                &self.cert_pem,
                &self.key_pem,
            ))
            .timeout(HANDSHAKE_TIMEOUT)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_port_sends_tls13_session_tickets() {
        let c = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
        std::fs::write(&cert, c.cert.pem()).unwrap();
        std::fs::write(&key, c.signing_key.serialize_pem()).unwrap();
        let id = TlsIdentity::load(&cert, &key).unwrap();
        let http: [&[u8]; 2] = [b"h2", b"http/1.1"];
        let websocket: [&[u8]; 1] = [b"http/1.1"];
        for alpn in [&http[..], &websocket[..]] {
            let cfg = id.server_config(alpn).unwrap();
            assert_eq!(cfg.send_tls13_tickets, 0);
            assert_eq!(cfg.alpn_protocols.len(), alpn.len());
        }
    }
}
