//! Who may use the server, end to end, with certificates made in the test
//! ([`freepush_e2e::pki`]): a TLS client with a client certificate and a
//! token is served; no token, a wrong token, plain text to the TLS port, a
//! client certificate from another CA and none at all are each refused
//! with their code, nothing is served to them, and the server goes on
//! serving; SIGHUP reloads the tokens without dropping a session; a
//! network address without authentication is refused; the metrics
//! endpoint beyond loopback is TLS; the `freepush` command line takes the
//! TLS and token options; a session's reconnect keeps them.

use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use freepush_client::{connect, pb, Client, ConnectOptions, ServingStatus, TlsOptions, Token};
use freepush_e2e::pki::{self, Pki, ROBOT_TOKEN, TOOL_TOKEN};
use freepush_e2e::{
    cli_binary, deadline_config, eventually, free_port, goal_session, observation, server_binary,
    Server, START,
};
use tonic::Code;

/// A budget no loaded test machine misses: these tests are about access.
const DEADLINE_MS: f64 = 2000.0;
const WRONG_TOKEN: &str = "not-a-token-of-this-server-0123";

fn strings(flags: &[String]) -> Vec<&str> {
    flags.iter().map(String::as_str).collect()
}

async fn connect_with(
    address: &str,
    tls: Option<TlsOptions>,
    token: Option<&str>,
) -> freepush_client::Result<Client> {
    connect(
        address,
        ConnectOptions {
            timeout: Duration::from_secs(10),
            retries: 0,
            tls,
            token: token.map(|t| Token::new(t).expect("a valid token")),
            ..Default::default()
        },
    )
    .await
}

fn plan_request() -> pb::PlanRequest {
    pb::PlanRequest {
        config: Some(deadline_config(DEADLINE_MS)),
        state: Some(pb::State {
            values: START.to_vec(),
        }),
        goal: Some(freepush_e2e::goal_msg(freepush_e2e::GOAL)),
    }
}

fn simulate_request() -> pb::SimulateRequest {
    pb::SimulateRequest {
        config: None,
        x0: Some(pb::State {
            values: START.to_vec(),
        }),
        controls: vec![pb::ControlInput { a: 0.1, xi: 0.0 }],
        dt: 0.1,
    }
}

/// Plan, Simulate, GetStats and Control are each refused with `code`.
async fn assert_every_call_refused(client: &Client, code: Code, who: &str) {
    let plan = client.plan(plan_request()).await.expect_err(who);
    assert_eq!(plan.code(), Some(code), "{who}: Plan: {plan}");
    let sim = client.simulate(simulate_request()).await.expect_err(who);
    assert_eq!(sim.code(), Some(code), "{who}: Simulate: {sim}");
    let stats = client.stats().await.expect_err(who);
    assert_eq!(stats.code(), Some(code), "{who}: GetStats: {stats}");
    let control = client
        .session(goal_session(DEADLINE_MS, who))
        .await
        .err()
        .unwrap_or_else(|| panic!("{who}: Control was opened"));
    assert_eq!(control.code(), Some(code), "{who}: Control: {control}");
}

/// A client refused before any call reaches the service: no connection,
/// or a call that fails on a broken transport. The error's text.
async fn assert_refused_at_transport(address: &str, tls: Option<TlsOptions>, who: &str) -> String {
    match connect_with(address, tls, Some(ROBOT_TOKEN)).await {
        Err(e) => {
            assert!(e.is_transport(), "{who}: {e:?}");
            e.to_string()
        }
        Ok(client) => {
            let e = client
                .stats()
                .await
                .expect_err(&format!("{who} was served"));
            // UNAVAILABLE, UNKNOWN or CANCELLED: the connection broke.
            assert!(e.is_transport(), "{who}: {e:?}");
            e.to_string()
        }
    }
}

/// One step of a session: the reply, not an error.
async fn one_step(client: &Client, name: &str) -> freepush_client::Session {
    let model = freepush_config::Config::default().model();
    let mut session = client
        .session(goal_session(DEADLINE_MS, name))
        .await
        .expect("open a session");
    session
        .step(observation(&model, &START, 0.0, 0))
        .await
        .expect("a step");
    session
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_a_token_is_served_and_everyone_else_refused() {
    let pki = Pki::new();
    let mut server = Server::start(&strings(&pki.serve_flags()));
    let https = server.https_address();

    // Served: the CA, the client certificate and a token.
    let good = connect_with(&https, Some(pki.client_tls()), Some(ROBOT_TOKEN))
        .await
        .expect("the trusted client connects");
    assert_eq!(good.health("").await.unwrap(), ServingStatus::Serving);
    let plan = good.plan(plan_request()).await.expect("Plan");
    assert!(plan.v.is_finite());
    let mut session = one_step(&good, "trusted").await;

    // No token, a wrong token: UNAUTHENTICATED on every call; health,
    // which needs none, answers.
    let no_token = connect_with(&https, Some(pki.client_tls()), None)
        .await
        .unwrap();
    assert_every_call_refused(&no_token, Code::Unauthenticated, "no token").await;
    assert_eq!(no_token.health("").await.unwrap(), ServingStatus::Serving);
    let wrong = connect_with(&https, Some(pki.client_tls()), Some(WRONG_TOKEN))
        .await
        .unwrap();
    assert_every_call_refused(&wrong, Code::Unauthenticated, "wrong token").await;

    // Plain text to the TLS port; a client certificate from another CA;
    // no client certificate; a client that does not trust the server's CA.
    let plain = format!("http://127.0.0.1:{}", server.port());
    assert_refused_at_transport(&plain, None, "plain text").await;
    assert_refused_at_transport(&https, Some(pki.stranger_tls()), "another CA's client").await;
    let no_cert = TlsOptions::from_files(Some(&pki.ca), None, None).unwrap();
    assert_refused_at_transport(&https, Some(no_cert), "no client certificate").await;
    let distrust = TlsOptions::from_files(
        Some(&pki.other_ca),
        Some(&pki.client_cert),
        Some(&pki.client_key),
    )
    .unwrap();
    let e = assert_refused_at_transport(&https, Some(distrust), "distrusting client").await;
    assert!(e.to_lowercase().contains("certificate"), "{e}");

    // The server is unaffected: the open session goes on, new calls are
    // served, and it served nothing to the refused: one Plan and the
    // trusted session's steps are all its solves, one its sessions.
    let model = freepush_config::Config::default().model();
    session
        .step(observation(&model, &START, 0.1, 1))
        .await
        .expect("the trusted session after the refusals");
    let again = connect_with(&https, Some(pki.client_tls()), Some(TOOL_TOKEN))
        .await
        .unwrap();
    let stats = again.stats().await.expect("GetStats with the other token");
    assert_eq!(stats.total_sessions, 1, "{stats:?}");
    assert_eq!(stats.solves, 3, "one Plan and two steps: {stats:?}");
    assert_eq!(stats.active_sessions, 1, "{stats:?}");
    // The session is shown with the name of the token it opened with.
    assert_eq!(stats.sessions[0].name, "trusted");
    assert_eq!(stats.sessions[0].caller, "robot-7");
    session
        .finish()
        .await
        .expect("the trusted session ends cleanly");
    assert!(server.try_wait().is_none(), "the server exited");
    assert!(server.panics().is_empty(), "{:?}", server.panics());

    // Each refusal was logged with the peer and why, no token ever.
    let log = server.stderr_tail();
    let refused_calls = log
        .lines()
        .filter(|l| l.contains("refused a call: UNAUTHENTICATED"))
        .collect::<Vec<_>>();
    assert!(refused_calls.len() >= 8, "{log}");
    assert!(
        refused_calls.iter().all(|l| l.contains("peer=127.0.0.1:")),
        "{refused_calls:#?}"
    );
    assert!(log.contains("reason=\"no authorization header\""), "{log}");
    assert!(log.contains("reason=\"unknown token\""), "{log}");
    let handshakes = log
        .lines()
        .filter(|l| l.contains("refused a connection: TLS handshake failed"))
        .collect::<Vec<_>>();
    // Plain text; the stranger's certificate; none; the client's alert.
    for why in [
        "InvalidContentType",
        "UnknownIssuer",
        "peer sent no certificates",
        "received fatal alert",
    ] {
        assert!(handshakes.iter().any(|l| l.contains(why)), "{why}: {log}");
    }
    assert!(
        handshakes.iter().all(|l| l.contains("peer=127.0.0.1:")),
        "{handshakes:#?}"
    );
    for secret in [ROBOT_TOKEN, TOOL_TOKEN, WRONG_TOKEN] {
        assert!(!log.contains(secret), "a token in the log");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_reloads_the_tokens_without_dropping_sessions() {
    let pki = Pki::new();
    let flags = ["--auth-token-file", &pki::path(&pki.tokens)];
    let server = Server::start(&flags);
    let robot = connect_with(server.address(), None, Some(ROBOT_TOKEN))
        .await
        .unwrap();
    let mut session = one_step(&robot, "before the reload").await;

    // The robot's token is revoked, a new one added.
    const NEW_TOKEN: &str = "the-new-token-after-sighup-42";
    std::fs::write(&pki.tokens, format!("{NEW_TOKEN} rotated\n")).unwrap();
    server.signal(libc::SIGHUP);
    let reloaded = eventually(Duration::from_secs(10), || async {
        server
            .stderr_tail()
            .contains("SIGHUP: reloaded the token file")
    })
    .await;
    assert!(reloaded, "{}", server.stderr_tail());
    let e = robot.stats().await.expect_err("a revoked token");
    assert_eq!(e.code(), Some(Code::Unauthenticated), "{e}");
    let rotated = connect_with(server.address(), None, Some(NEW_TOKEN))
        .await
        .unwrap();
    rotated.stats().await.expect("the new token");

    // The session opened with the old token was not dropped.
    let model = freepush_config::Config::default().model();
    session
        .step(observation(&model, &START, 0.1, 1))
        .await
        .expect("the open session after the reload");
    assert_eq!(session.reconnects(), 0);

    // An invalid file is not taken: the tokens in force stay.
    std::fs::write(&pki.tokens, "short\n").unwrap();
    server.signal(libc::SIGHUP);
    let kept = eventually(Duration::from_secs(10), || async {
        server.stderr_tail().contains("the previous tokens stay")
    })
    .await;
    assert!(kept, "{}", server.stderr_tail());
    rotated.stats().await.expect("the tokens in force stay");
    session.finish().await.unwrap();
}

/// `serve` with `args` (no seeding) until it exits or 20 s pass.
fn serve_exits(args: &[&str]) -> std::process::Output {
    let mut child = Command::new(server_binary())
        .args(["serve", "--no-seed-templates"])
        .args(args)
        .env_remove("FREEPUSH_LISTEN")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn freepush-server");
    let end = std::time::Instant::now() + Duration::from_secs(20);
    while child.try_wait().expect("waitpid").is_none() {
        if std::time::Instant::now() > end {
            let _ = child.kill();
            panic!("serve {args:?} did not exit");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("output")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_network_address_needs_authentication_or_insecure() {
    let pki = Pki::new();
    for listen in ["0.0.0.0:0", "[::]:0"] {
        let out = serve_exits(&["--listen", listen]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{listen}: {err}");
        assert!(out.stdout.is_empty(), "{listen}: it listened");
        for flag in [
            "--auth-token-file",
            "--tls-cert",
            "--tls-client-ca",
            "--insecure",
        ] {
            assert!(err.contains(flag), "{listen}: {flag} not named: {err}");
        }
    }
    // TLS without client authentication only encrypts: refused too.
    let mut tls = vec!["--listen", "0.0.0.0:0"];
    let tls_flags = pki.tls_flags();
    tls.extend(strings(&tls_flags));
    let out = serve_exits(&tls);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tls-cert alone"));

    // With tokens, or --insecure on purpose, it serves (loopback always).
    let tokens = pki::path(&pki.tokens);
    let secured = Server::start_on("0.0.0.0:0", &["--auth-token-file", &tokens]);
    let c = connect_with(
        &format!("127.0.0.1:{}", secured.port()),
        None,
        Some(ROBOT_TOKEN),
    )
    .await
    .unwrap();
    c.stats().await.expect("served with a token");
    assert!(secured.stderr_tail().contains("tokens without TLS"));
    let open = Server::start_on("0.0.0.0:0", &["--insecure"]);
    let c = connect_with(&format!("127.0.0.1:{}", open.port()), None, None)
        .await
        .unwrap();
    c.stats().await.expect("served open on purpose");
    assert!(open.stderr_tail().contains("--insecure"));
}

/// One HTTP/1.1 `GET /metrics` over TLS to 127.0.0.1:`port`, trusting
/// `pki`'s CA and showing its client certificate: the whole answer.
async fn metrics_over_tls(pki: &Pki, port: u16) -> std::io::Result<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio_rustls::rustls::pki_types::pem::PemObject;
    use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
    use tokio_rustls::rustls::{self, RootCertStore};

    let mut roots = RootCertStore::empty();
    for cert in CertificateDer::pem_file_iter(&pki.ca).unwrap() {
        roots.add(cert.unwrap()).unwrap();
    }
    let chain = CertificateDer::pem_file_iter(&pki.client_cert)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    let key = PrivateKeyDer::from_pem_file(&pki.client_key).unwrap();
    #[allow(deprecated)] // ring, as the server (see its tls module)
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_client_auth_cert(chain, key)
        .unwrap();
    let tcp = tokio::net::TcpStream::connect(("127.0.0.1", port)).await?;
    let mut tls = tokio_rustls::TlsConnector::from(Arc::new(config))
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await?;
    tls.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .await?;
    let mut answer = String::new();
    tokio::time::timeout(Duration::from_secs(10), tls.read_to_string(&mut answer))
        .await
        .map_err(|_| std::io::Error::other("no answer within 10 s"))??;
    Ok(answer)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_metrics_endpoint_beyond_loopback_is_tls() {
    let pki = Pki::new();
    let port = free_port();
    let mut flags = pki.serve_flags();
    flags.extend(["--metrics-listen".into(), format!("0.0.0.0:{port}")]);
    let server = Server::start(&strings(&flags));

    let answer = metrics_over_tls(&pki, port)
        .await
        .expect("metrics over TLS");
    assert!(answer.starts_with("HTTP/1.1 200 OK\r\n"), "{answer}");
    assert!(answer.contains("\nfreepush_"), "{answer}");

    // Plain HTTP gets no metrics.
    let plain = tokio::task::spawn_blocking(move || {
        use std::io::{Read, Write};
        let mut c = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        let _ = c.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
        let mut got = Vec::new();
        let _ = c.read_to_end(&mut got);
        String::from_utf8_lossy(&got).to_string()
    })
    .await
    .unwrap();
    assert!(!plain.contains("freepush_"), "{plain}");
    assert!(!plain.starts_with("HTTP/1.1 200"), "{plain}");
    let refused = eventually(Duration::from_secs(10), || async {
        server
            .stderr_tail()
            .lines()
            .any(|l| l.contains("TLS handshake failed") && l.contains("endpoint=\"metrics\""))
    })
    .await;
    assert!(refused, "{}", server.stderr_tail());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_command_line_takes_tls_and_a_token() {
    let pki = Pki::new();
    let server = Server::start(&strings(&pki.serve_flags()));
    let https = server.https_address();
    let run = |extra: &[&str], token: Option<&str>| {
        let mut cmd = Command::new(cli_binary());
        cmd.args(extra)
            .args(["--server", &https])
            .env("FREEPUSH_CLIENT_TLS_CA", &pki.ca)
            .env("FREEPUSH_CLIENT_TLS_CERT", &pki.client_cert)
            .env("FREEPUSH_CLIENT_TLS_KEY", &pki.client_key)
            .env_remove("FREEPUSH_CLIENT_TOKEN")
            .env_remove("FREEPUSH_CLIENT_TOKEN_FILE")
            .stdin(Stdio::null());
        if let Some(t) = token {
            cmd.env("FREEPUSH_CLIENT_TOKEN", t);
        }
        cmd.output().expect("run freepush")
    };
    // Health needs no token.
    let out = run(&["health"], None);
    assert!(out.status.success(), "{out:?}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "SERVING");
    // Stats with the token from the environment, then from a file.
    let out = run(&["stats"], Some(ROBOT_TOKEN));
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"total_sessions\""));
    let token_file = pki.dir.join("client-token");
    std::fs::write(&token_file, format!("{TOOL_TOKEN}\n")).unwrap();
    let out = run(&["stats", "--token-file", &pki::path(&token_file)], None);
    assert!(out.status.success(), "{out:?}");
    // Without it: refused, saying why.
    let out = run(&["stats"], None);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("UNAUTHENTICATED"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_reconnects_with_its_tls_and_token() {
    let pki = Pki::new();
    let flags = pki.serve_flags();
    let first = Server::start(&strings(&flags));
    let port = first.port();
    let https = first.https_address();
    let client = connect_with(&https, Some(pki.client_tls()), Some(ROBOT_TOKEN))
        .await
        .unwrap();
    let mut session = one_step(&client, "survivor").await;

    // The server dies hard; another with the same files comes up on the port.
    first.signal(libc::SIGKILL);
    drop(first);
    let second = Server::start_on(&format!("127.0.0.1:{port}"), &strings(&flags));
    let model = freepush_config::Config::default().model();
    let reply = session
        .step(observation(&model, &START, 0.1, 1))
        .await
        .expect("the session carries on on the new server, over TLS with its token");
    assert!(reply.v.is_finite());
    assert_eq!(session.reconnects(), 1);
    let stats = client.stats().await.expect("the client's calls too");
    assert_eq!(stats.sessions.len(), 1, "{stats:?}");
    assert_eq!(stats.sessions[0].caller, "robot-7");
    assert!(
        !second.stderr_tail().contains("refused"),
        "{}",
        second.stderr_tail()
    );
    session.finish().await.unwrap();
}
