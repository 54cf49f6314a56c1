//! TLS for `openpis://` / `wss://` endpoints (rustls with the ring provider): how the client
//! trusts a server's certificate, the server's configuration, and one-line handshake errors.
//!
//! The client trusts exactly one of: the Mozilla roots (no options), a site CA (only that CA,
//! never also the public roots, and the certificate must name the host), a pinned certificate
//! (its SHA-256 must match; names and issuer are not checked), or a CA and a pin together (both
//! must hold). Handshake signatures are always verified with the provider's algorithms. A TLS
//! endpoint never falls back to plain.

use std::fmt;
use std::path::Path;
use std::sync::Arc;

use policy_api::CertificatePin;
use rustls::client::WebPkiServerVerifier;
use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName, UnixTime};
use rustls::{CertificateError, DigitallySignedStruct, OtherError, SignatureScheme};
use sha2::{Digest, Sha256};

/// How the client checks a TLS server's certificate.
#[derive(Clone, Debug, Default)]
pub struct TlsOptions {
    /// PEM certificates of the site CA; when set, only these are trusted (not the Mozilla
    /// roots).
    pub ca_pem: Option<Vec<u8>>,
    /// The one server certificate accepted, by the SHA-256 of its DER bytes.
    pub pinned: Option<CertificatePin>,
}

impl TlsOptions {
    /// Options from a CA file and a pin, each optional (the manifest's `[tls]`, the CLI's
    /// `--tls-ca` and `--tls-pin`).
    pub fn load(ca_file: Option<&Path>, pinned: Option<CertificatePin>) -> Result<Self, String> {
        let ca_pem = ca_file
            .map(|path| {
                std::fs::read(path).map_err(|e| format!("TLS CA file {}: {e}", path.display()))
            })
            .transpose()?;
        Ok(Self { ca_pem, pinned })
    }

    /// True when anything beyond the Mozilla roots is configured.
    pub fn is_configured(&self) -> bool {
        self.ca_pem.is_some() || self.pinned.is_some()
    }
}

/// The SHA-256 of a certificate's DER bytes.
pub fn certificate_pin(der: &[u8]) -> CertificatePin {
    CertificatePin(Sha256::digest(der).into())
}

/// The pin of the first (end-entity) certificate in PEM data, as `usvla policy serve` prints it.
pub fn pem_certificate_pin(pem: &[u8]) -> Result<CertificatePin, String> {
    let first = CertificateDer::pem_slice_iter(pem)
        .next()
        .ok_or("TLS certificate: no certificate in the PEM data")?
        .map_err(|e| format!("TLS certificate: {e}"))?;
    Ok(certificate_pin(&first))
}

/// The ring crypto provider (lean builds: no aws-lc-rs C build). rustls 0.23.48 deprecates it
/// only because ring lacks post-quantum key exchange.
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The rustls client configuration for `options`.
pub fn client_config(options: &TlsOptions) -> Result<Arc<rustls::ClientConfig>, String> {
    let provider = provider();
    let mut roots = rustls::RootCertStore::empty();
    match &options.ca_pem {
        Some(pem) => {
            for cert in CertificateDer::pem_slice_iter(pem) {
                let cert = cert.map_err(|e| format!("TLS CA: {e}"))?;
                roots.add(cert).map_err(|e| format!("TLS CA: {e}"))?;
            }
            if roots.is_empty() {
                return Err("TLS CA: no certificate in the PEM data".into());
            }
        }
        None => roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned()),
    }
    let chain = WebPkiServerVerifier::builder_with_provider(Arc::new(roots), Arc::clone(&provider))
        .build()
        .map_err(|e| format!("TLS CA: {e}"))?;
    let builder = rustls::ClientConfig::builder_with_provider(Arc::clone(&provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS configuration: {e}"))?;
    let config = match options.pinned {
        None => builder.with_webpki_verifier(chain),
        Some(pin) => builder
            .dangerous()
            .with_custom_certificate_verifier(Arc::new(PinnedVerifier {
                pin,
                chain: options.ca_pem.is_some().then_some(chain),
                algorithms: provider.signature_verification_algorithms,
            })),
    }
    .with_no_client_auth();
    Ok(Arc::new(config))
}

/// Accepts only the pinned end-entity certificate (and, with a CA, only if the CA's chain and
/// name checks pass too); handshake signatures are verified as by the webpki verifier.
#[derive(Debug)]
struct PinnedVerifier {
    pin: CertificatePin,
    chain: Option<Arc<WebPkiServerVerifier>>,
    algorithms: rustls::crypto::WebPkiSupportedAlgorithms,
}

/// The presented certificate is not the pinned one.
#[derive(Debug)]
struct PinMismatch {
    presented: CertificatePin,
    pinned: CertificatePin,
}

impl fmt::Display for PinMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "the server's certificate {} does not match the pinned {}",
            self.presented, self.pinned
        )
    }
}

impl std::error::Error for PinMismatch {}

impl ServerCertVerifier for PinnedVerifier {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        intermediates: &[CertificateDer<'_>],
        server_name: &ServerName<'_>,
        ocsp_response: &[u8],
        now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        if let Some(chain) = &self.chain {
            chain.verify_server_cert(end_entity, intermediates, server_name, ocsp_response, now)?;
        }
        let presented = certificate_pin(end_entity);
        if presented != self.pin {
            let mismatch = PinMismatch {
                presented,
                pinned: self.pin,
            };
            return Err(CertificateError::Other(OtherError(Arc::new(mismatch))).into());
        }
        Ok(ServerCertVerified::assertion())
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.algorithms)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.algorithms)
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.algorithms.supported_schemes()
    }
}

/// A rustls server configuration from a PEM certificate chain and a PEM private key.
pub fn server_config(
    cert_chain_pem: &[u8],
    key_pem: &[u8],
) -> Result<Arc<rustls::ServerConfig>, String> {
    let certs = CertificateDer::pem_slice_iter(cert_chain_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("TLS certificate: {e}"))?;
    if certs.is_empty() {
        return Err("TLS certificate: no certificate in the PEM data".into());
    }
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| format!("TLS key: {e}"))?;
    let config = rustls::ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS configuration: {e}"))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| format!("TLS certificate and key: {e}"))?;
    Ok(Arc::new(config))
}

/// One line saying why a handshake with `host` failed, naming the certificate check that
/// refused it.
pub fn describe_handshake_error(error: &rustls::Error, options: &TlsOptions, host: &str) -> String {
    let rustls::Error::InvalidCertificate(refusal) = error else {
        return match error {
            rustls::Error::InvalidMessage(_) => {
                format!("{host} did not answer with TLS (a plain ws:// server?)")
            }
            rustls::Error::AlertReceived(alert) => {
                format!("{host} ended the handshake ({alert:?})")
            }
            other => format!("handshake with {host} failed: {other}"),
        };
    };
    match refusal {
        CertificateError::Other(OtherError(inner)) => match inner.downcast_ref::<PinMismatch>() {
            Some(mismatch) => mismatch.to_string(),
            None => format!("the server's certificate was refused: {inner}"),
        },
        CertificateError::UnknownIssuer if options.ca_pem.is_some() => {
            "the server's certificate is not issued by the configured CA (unknown issuer)".into()
        }
        CertificateError::UnknownIssuer => "the server's certificate is not issued by a public \
            root CA (unknown issuer): configure the site CA or pin the certificate"
            .into(),
        CertificateError::BadSignature => "the server's certificate has a bad signature (a CA \
            of the trusted CA's name but another key signed it?)"
            .into(),
        CertificateError::NotValidForNameContext { presented, .. } => format!(
            "the server's certificate is not valid for the name {host} (name mismatch; it names {})",
            if presented.is_empty() {
                "nothing".to_string()
            } else {
                presented
                    .iter()
                    .map(|name| dns_name(name))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        ),
        CertificateError::NotValidForName => {
            format!("the server's certificate is not valid for the name {host} (name mismatch)")
        }
        other => format!("the server's certificate was refused: {other}"),
    }
}

/// `localhost` for webpki's `DnsName("localhost")`; other subject names as webpki writes them.
fn dns_name(presented: &str) -> &str {
    presented
        .strip_prefix("DnsName(\"")
        .and_then(|rest| rest.strip_suffix("\")"))
        .unwrap_or(presented)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ca_file_must_hold_a_certificate() {
        assert!(client_config(&TlsOptions::default()).is_ok());
        let e = client_config(&TlsOptions {
            ca_pem: Some(b"not pem".to_vec()),
            pinned: None,
        })
        .unwrap_err();
        assert!(e.contains("no certificate"), "{e}");
        let e = TlsOptions::load(Some(Path::new("/nonexistent/ca.pem")), None).unwrap_err();
        assert!(e.contains("/nonexistent/ca.pem"), "{e}");
    }

    #[test]
    fn the_pin_is_the_sha256_of_the_first_certificate() {
        let certified = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        let pin = pem_certificate_pin(certified.cert.pem().as_bytes()).unwrap();
        assert_eq!(pin, certificate_pin(certified.cert.der()));
        assert_eq!(pin.to_string().len(), "SHA256:".len() + 64);
        assert!(pem_certificate_pin(b"junk").is_err());
    }
}
