//! Certificates and tokens made inside a test: a CA (rcgen), a server
//! certificate for `localhost` and `127.0.0.1` signed by it, a client
//! certificate signed by it, and a second CA with a client certificate of
//! its own (a stranger), all written as PEM files into a directory of the
//! test's that is removed on drop; and a token file.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use freepush_client::TlsOptions;
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};

/// A certificate authority.
pub struct Ca {
    issuer: CertifiedIssuer<'static, KeyPair>,
}

impl Ca {
    pub fn new(name: &str) -> Ca {
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let key = KeyPair::generate().expect("CA key");
        Ca {
            issuer: CertifiedIssuer::self_signed(params, key).expect("CA certificate"),
        }
    }

    pub fn cert_pem(&self) -> String {
        self.issuer.pem()
    }

    /// A certificate (PEM) and its key (PEM) for `names` (DNS names or IP
    /// addresses), for `purpose`.
    pub fn issue(&self, names: &[&str], purpose: ExtendedKeyUsagePurpose) -> (String, String) {
        let mut params =
            CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>())
                .expect("leaf params");
        params.distinguished_name.push(
            DnType::CommonName,
            names.first().copied().unwrap_or("client"),
        );
        params.extended_key_usages = vec![purpose];
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        let key = KeyPair::generate().expect("leaf key");
        let cert = params
            .signed_by(&key, &self.issuer)
            .expect("leaf certificate");
        (cert.pem(), key.serialize_pem())
    }
}

/// Tokens of the test token file.
pub const ROBOT_TOKEN: &str = "robot-7-token-0123456789abcdef";
pub const TOOL_TOKEN: &str = "ops-tool-token-fedcba9876543210";

/// The PEM files and token file of one test, in a directory of its own.
pub struct Pki {
    pub dir: PathBuf,
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
    /// A client certificate from another CA.
    pub stranger_cert: PathBuf,
    pub stranger_key: PathBuf,
    /// The CA that signed the stranger.
    pub other_ca: PathBuf,
    /// `ROBOT_TOKEN robot-7` and `TOOL_TOKEN ops-tool`.
    pub tokens: PathBuf,
}

static NEXT: AtomicU32 = AtomicU32::new(0);

impl Pki {
    pub fn new() -> Pki {
        let dir = std::env::temp_dir().join(format!(
            "freepush-pki-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).expect("the PKI directory");
        let write = |name: &str, text: &str| {
            let path = dir.join(name);
            std::fs::write(&path, text).expect("write a PEM file");
            path
        };
        let ca = Ca::new("freepush test CA");
        let other = Ca::new("another CA");
        let (server_cert, server_key) = ca.issue(
            &["localhost", "127.0.0.1"],
            ExtendedKeyUsagePurpose::ServerAuth,
        );
        let (client_cert, client_key) = ca.issue(&["robot-7"], ExtendedKeyUsagePurpose::ClientAuth);
        let (stranger_cert, stranger_key) =
            other.issue(&["stranger"], ExtendedKeyUsagePurpose::ClientAuth);
        Pki {
            ca: write("ca.pem", &ca.cert_pem()),
            server_cert: write("server.pem", &server_cert),
            server_key: write("server.key", &server_key),
            client_cert: write("client.pem", &client_cert),
            client_key: write("client.key", &client_key),
            stranger_cert: write("stranger.pem", &stranger_cert),
            stranger_key: write("stranger.key", &stranger_key),
            other_ca: write("other-ca.pem", &other.cert_pem()),
            tokens: write(
                "tokens",
                &format!("# test tokens\n{ROBOT_TOKEN} robot-7\n{TOOL_TOKEN} ops-tool\n"),
            ),
            dir,
        }
    }

    /// `serve`'s flags for TLS with client certificates and the tokens.
    pub fn serve_flags(&self) -> Vec<String> {
        let mut flags = self.tls_flags();
        flags.extend(["--tls-client-ca".to_string(), path(&self.ca)]);
        flags.extend(["--auth-token-file".to_string(), path(&self.tokens)]);
        flags
    }

    /// `serve`'s flags for TLS alone (server certificate and key).
    pub fn tls_flags(&self) -> Vec<String> {
        vec![
            "--tls-cert".into(),
            path(&self.server_cert),
            "--tls-key".into(),
            path(&self.server_key),
        ]
    }

    /// The client's TLS: trusting the test CA, with the client certificate.
    pub fn client_tls(&self) -> TlsOptions {
        TlsOptions::from_files(
            Some(&self.ca),
            Some(&self.client_cert),
            Some(&self.client_key),
        )
        .expect("the client's PEM files")
    }

    /// Trusting the test CA, with the stranger's certificate.
    pub fn stranger_tls(&self) -> TlsOptions {
        TlsOptions::from_files(
            Some(&self.ca),
            Some(&self.stranger_cert),
            Some(&self.stranger_key),
        )
        .expect("the stranger's PEM files")
    }
}

impl Default for Pki {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for Pki {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// `path` as a flag value.
pub fn path(p: &Path) -> String {
    p.to_str().expect("a UTF-8 temp path").to_string()
}
