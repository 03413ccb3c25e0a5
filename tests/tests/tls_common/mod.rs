//! Test PKI of the TLS end-to-end tests: a CA and certificates made at test time by `rcgen`.
#![allow(dead_code)] // each test binary uses its own subset
#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::path::PathBuf;

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

/// A certificate authority made for one test.
pub struct Ca {
    issuer: CertifiedIssuer<'static, KeyPair>,
}

impl Ca {
    pub fn new(name: &str) -> Self {
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        Ca {
            issuer: CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap(),
        }
    }

    pub fn pem(&self) -> String {
        self.issuer.pem()
    }

    /// A leaf certificate and its key (PEM) for `common_name`, valid for loopback.
    pub fn leaf(&self, common_name: &str, usage: ExtendedKeyUsagePurpose) -> (String, String) {
        let mut params =
            CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
        params
            .distinguished_name
            .push(DnType::CommonName, common_name);
        params.extended_key_usages = vec![usage];
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        (cert.pem(), key.serialize_pem())
    }
}

/// The files one TLS test gives the server, in a temporary directory.
pub struct Pki {
    /// Where the PEM files are.
    pub dir: tempfile::TempDir,
    /// The CA that signed `server.crt` (written as `ca.crt`).
    pub ca: Ca,
    /// A CA nobody trusts.
    pub other_ca: Ca,
}

impl Pki {
    /// `server.crt`, `server.key` (for localhost and 127.0.0.1) and `ca.crt` in a new temporary
    /// directory.
    pub fn new() -> Self {
        let pki = Pki {
            dir: tempfile::tempdir().unwrap(),
            ca: Ca::new("abp test CA"),
            other_ca: Ca::new("some other CA"),
        };
        let (cert, key) = pki
            .ca
            .leaf("abp-server", ExtendedKeyUsagePurpose::ServerAuth);
        pki.write("server.crt", &cert);
        pki.write("server.key", &key);
        pki.write("ca.crt", &pki.ca.pem());
        pki
    }

    /// Writes `text` to the file `name` in the directory.
    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    /// The path of the file `name`, as a flag value.
    pub fn path(&self, name: &str) -> String {
        self.dir.path().join(name).to_str().unwrap().to_owned()
    }

    /// A client configuration that trusts `ca`.
    pub fn trust(ca: &Ca) -> ClientTlsConfig {
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca.pem()))
    }

    /// A client certificate for `common_name` signed by `ca`.
    pub fn client_identity(ca: &Ca, common_name: &str) -> Identity {
        let (cert, key) = ca.leaf(common_name, ExtendedKeyUsagePurpose::ClientAuth);
        Identity::from_pem(cert, key)
    }
}
