//! How a TLS policy endpoint's certificate is trusted: a site CA, a pinned certificate, or both
//! (the manifest's `[tls]` section, `usvla policy check --tls-ca/--tls-pin`).
//!
//! A pin is the SHA-256 of the end-entity certificate's DER bytes, written like the audit key
//! fingerprints: `SHA256:` and 64 hexadecimal digits (`usvla policy serve` prints its own).

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The SHA-256 of a server's end-entity certificate (DER), the one certificate a pin accepts.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct CertificatePin(pub [u8; 32]);

impl fmt::Display for CertificatePin {
    /// `SHA256:` and 64 lowercase hexadecimal digits.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SHA256:")?;
        self.0.iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

impl fmt::Debug for CertificatePin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// A pin that is not `SHA256:` and 64 hexadecimal digits.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a certificate pin: expected SHA256: and 64 hexadecimal digits")]
pub struct PinError(pub String);

impl FromStr for CertificatePin {
    type Err = PinError;

    /// Parses `SHA256:` and 64 hexadecimal digits (either case).
    fn from_str(text: &str) -> Result<Self, PinError> {
        let refused = || PinError(text.chars().take(80).collect());
        let hex = text.strip_prefix("SHA256:").ok_or_else(refused)?.as_bytes();
        if hex.len() != 64 {
            return Err(refused());
        }
        let digit = |c: u8| char::from(c).to_digit(16).map(|d| d as u8);
        let mut bytes = [0u8; 32];
        for (byte, pair) in bytes.iter_mut().zip(hex.chunks_exact(2)) {
            *byte = digit(pair[0])
                .zip(digit(pair[1]))
                .map(|(h, l)| h << 4 | l)
                .ok_or_else(refused)?;
        }
        Ok(Self(bytes))
    }
}

impl TryFrom<String> for CertificatePin {
    type Error = PinError;

    fn try_from(text: String) -> Result<Self, PinError> {
        text.parse()
    }
}

impl From<CertificatePin> for String {
    fn from(pin: CertificatePin) -> Self {
        pin.to_string()
    }
}

/// `[tls]` of a manifest: how the server's certificate is checked. With `ca_file` only that CA
/// (not the public web roots) is trusted and the certificate must name the endpoint's host;
/// with `pinned_sha256` only that certificate is accepted, whatever names it holds; with both,
/// both must hold. Without the section a TLS endpoint is checked against the Mozilla roots.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsManifest {
    /// PEM file of the site CA (relative to the manifest's directory).
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// The server certificate's SHA-256 (`SHA256:` and 64 hex digits).
    #[serde(default)]
    pub pinned_sha256: Option<CertificatePin>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pins_print_and_parse_like_audit_fingerprints() {
        let pin = CertificatePin([0xab; 32]);
        let text = pin.to_string();
        assert_eq!(text, format!("SHA256:{}", "ab".repeat(32)));
        assert_eq!(text.parse::<CertificatePin>().unwrap(), pin);
        assert_eq!(
            text.to_uppercase()
                .replace("SHA256:AB", "SHA256:ab")
                .parse::<CertificatePin>()
                .unwrap(),
            pin
        );
        for bad in [
            "",
            "ab".repeat(32).as_str(),
            &format!("sha256:{}", "ab".repeat(32)),
            &format!("SHA256:{}", "ab".repeat(31)),
            &format!("SHA256:{}zz", "ab".repeat(31)),
            &format!("SHA256:{}é", "ab".repeat(31)),
        ] {
            let e = bad.parse::<CertificatePin>().unwrap_err();
            assert!(e.to_string().contains("SHA256:"), "{e}");
        }
    }
}
