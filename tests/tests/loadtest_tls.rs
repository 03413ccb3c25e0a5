//! The client's TLS and token options end to end: a mutual-TLS `abp-server` with bearer tokens (certificates
//! made here by `rcgen`), driven by `abp-client loadtest`'s robots through the client's replica pool
//! (`--tls-ca`, `--tls-cert`, `--tls-key`, `--token-file`). With the right CA, certificate and token
//! every robot is served without an error; a wrong token is refused at once with UNAUTHENTICATED (not
//! retried until the start-up timeout), and a client that does not trust the server's CA never connects.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod tls_common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use abp_client::link::transport::{Security, ServerPool};
use abp_loadtest::{LoadConfig, run_load};
use abp_tests::{ServerProcess, oracle_model_dir};
use rcgen::ExtendedKeyUsagePurpose;
use tls_common::Ca;
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

const ROBOTS: usize = 4;
const TOKENS: &str = "# cell 3\nrobot-1:tok-robot-1-secret\n";
/// The start-up wait of the refused runs: a refusal must come long before it.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(5);

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn config(startup_timeout: Duration) -> LoadConfig {
    LoadConfig {
        startup_timeout,
        ..LoadConfig::new(ROBOTS, Duration::from_secs(2))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robots_stream_over_mutual_tls_with_a_token_and_bad_credentials_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ca = Ca::new("abp test CA");
    let (server_cert, server_key) = ca.leaf("abp-server", ExtendedKeyUsagePurpose::ServerAuth);
    let (client_cert, client_key) = ca.leaf("robot-1", ExtendedKeyUsagePurpose::ClientAuth);
    let ca_pem = ca.pem();
    let paths = [
        write(d, "server.crt", &server_cert),
        write(d, "server.key", &server_key),
        write(d, "ca.crt", &ca_pem),
        write(d, "tokens", TOKENS),
    ];
    let client_cert_path = write(d, "client.crt", &client_cert);
    let client_key_path = write(d, "client.key", &client_key);
    let token = write(d, "token", "robot-1:tok-robot-1-secret\n");
    let wrong_token = write(d, "wrong", "tok-guessed-secret\n");
    let other_ca = write(d, "other-ca.crt", &Ca::new("some other CA").pem());
    let s = |p: &PathBuf| p.to_str().unwrap().to_owned();
    let harness_tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&ca_pem))
        .identity(Identity::from_pem(&client_cert, &client_key));
    let server = ServerProcess::start_tls(
        &oracle_model_dir(),
        &[
            "--tls-cert",
            &s(&paths[0]),
            "--tls-key",
            &s(&paths[1]),
            "--tls-client-ca",
            &s(&paths[2]),
            "--auth-tokens",
            &s(&paths[3]),
        ],
        harness_tls,
    )
    .await
    .unwrap();
    let url = server.url();
    assert!(url.starts_with("https://"), "{url}");
    let pool = |ca: &Path, token: &Path| {
        let security = Security::load(
            Some(ca),
            Some(&client_cert_path),
            Some(&client_key_path),
            Some(token),
        )
        .unwrap();
        Arc::new(ServerPool::new(&url, security).unwrap())
    };

    let report = run_load(
        pool(&paths[2], &token),
        &config(Duration::from_secs(10)),
        &mut |_| {},
        async {},
    )
    .await
    .unwrap();
    println!("{}", report.table());
    assert_eq!(report.robots_never_served, 0);
    assert!(
        report.errors_by_code.is_empty(),
        "{:?}",
        report.errors_by_code
    );
    assert_eq!(report.stream_breaks, 0);
    assert!(
        report.inferences >= ROBOTS as u64 * 30,
        "{}",
        report.inferences
    );
    // Served in the measured window, none refused. (Not `holds`: 99 % of the 30 Hz demand needs
    // round trips under a tick period, a speed this test does not assert on a shared machine.)
    assert!(
        report.served > 0 && report.demanded > 0,
        "{}",
        report.table()
    );
    assert_eq!(report.refused, 0);

    let started = Instant::now();
    let e = run_load(
        pool(&paths[2], &wrong_token),
        &config(STARTUP_TIMEOUT),
        &mut |_| {},
        async {},
    )
    .await
    .unwrap_err()
    .to_string();
    assert!(e.contains("refused the client: Unauthenticated"), "{e}");
    assert!(
        !e.contains("guessed"),
        "the token leaked into the error: {e}"
    );
    assert!(
        started.elapsed() < STARTUP_TIMEOUT / 2,
        "refusal was retried"
    );

    let e = run_load(
        pool(&other_ca, &token),
        &config(Duration::from_secs(1)),
        &mut |_| {},
        async {},
    )
    .await
    .unwrap_err()
    .to_string();
    println!("other CA: {e}");
    assert!(
        e.contains("connect: ") && e.contains("UnknownIssuer"),
        "{e}"
    );
}
