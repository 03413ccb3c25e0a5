//! The server's settings through every layer, and the checks of the merged result.

use std::path::PathBuf;

use super::*;

fn cli(args: &[&str]) -> Cli {
    abp_config::try_parse_flags_from::<Cli, Settings, _, _>(
        std::iter::once("abp-server").chain(args.iter().copied()),
    )
    .unwrap()
}

/// The settings of `cli` over the TOML `file` (none when empty) with `env` as the whole environment.
fn load(mut cli: Cli, file: &str, env: &[(&str, &str)]) -> Result<Settings, ConfigError> {
    let dir = tempfile::tempdir().unwrap();
    if !file.is_empty() {
        let path = dir.path().join("server.toml");
        std::fs::write(&path, file).unwrap();
        cli.config = Some(path);
    }
    Ok(Settings::loader(&cli)
        .env_vars(env.iter().copied())
        .load()?)
}

/// Flags `args` over the TOML `file` over the defaults, checked (no environment).
fn merge(args: &[&str], file: &str) -> Result<ServerConfig, ConfigError> {
    ServerConfig::from_settings(load(cli(args), file, &[])?)
}

fn merge_err(args: &[&str], file: &str) -> String {
    merge(args, file).unwrap_err().to_string()
}

#[test]
fn connection_settings_have_defaults_flags_win_and_bad_values_are_refused() {
    let base = ["--model", "m", "--plaintext"];
    let c = merge(&base, "").unwrap();
    assert_eq!(
        c.connections,
        ConnectionSettings {
            max_connections: DEFAULT_MAX_CONNECTIONS,
            max_connections_per_ip: DEFAULT_MAX_CONNECTIONS_PER_IP,
            idle_timeout: Duration::from_secs_f64(DEFAULT_IDLE_TIMEOUT_S),
            tls_handshake_timeout: Duration::from_secs_f64(DEFAULT_TLS_HANDSHAKE_TIMEOUT_S),
            http2_keepalive_interval: Duration::from_secs_f64(DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S),
            http2_keepalive_timeout: Duration::from_secs_f64(DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S),
            max_age: None,
        }
    );
    let file = "max_connections = 100\nmax_connections_per_ip = 10\nidle_timeout_s = 5.0\n\
         tls_handshake_timeout_s = 2.0\nhttp2_keepalive_interval_s = 7.0\nhttp2_keepalive_timeout_s = 3.0\n";
    let flags = [
        &base[..],
        &["--max-connections-per-ip", "4", "--idle-timeout-s", "0.5"],
    ]
    .concat();
    let c = merge(&flags, file).unwrap().connections;
    assert_eq!((c.max_connections, c.max_connections_per_ip), (100, 4));
    assert_eq!(
        (
            c.idle_timeout,
            c.tls_handshake_timeout,
            c.http2_keepalive_interval,
            c.http2_keepalive_timeout
        ),
        (
            Duration::from_millis(500),
            Duration::from_secs(2),
            Duration::from_secs(7),
            Duration::from_secs(3)
        )
    );
    for bad in [
        &["--max-connections", "0"][..],
        &["--max-connections-per-ip", "0"],
        &["--idle-timeout-s", "0"],
        &["--tls-handshake-timeout-s=-1"],
        &["--http2-keepalive-interval-s", "NaN"],
        &["--http2-keepalive-timeout-s", "1e30"],
    ] {
        let args = [&base[..], bad].concat();
        assert!(merge(&args, "").is_err(), "{bad:?}");
    }
}

#[test]
fn connection_age_is_off_by_default_and_its_grace_may_be_zero() {
    let base = ["--model", "m", "--plaintext"];
    assert_eq!(merge(&base, "").unwrap().connections.max_age, None);
    let c = merge(&base, "max_connection_age_s = 300.0\n").unwrap();
    assert_eq!(
        c.connections.max_age,
        Some(ConnectionAge {
            max_age: Duration::from_secs(300),
            grace: Duration::from_secs_f64(DEFAULT_MAX_CONNECTION_AGE_GRACE_S),
        })
    );
    let flags = [
        &base[..],
        &[
            "--max-connection-age-s",
            "0.02",
            "--max-connection-age-grace-s",
            "0",
        ],
    ]
    .concat();
    let c = merge(&flags, "max_connection_age_s = 300.0\n").unwrap();
    assert_eq!(
        c.connections.max_age,
        Some(ConnectionAge {
            max_age: Duration::from_millis(20),
            grace: Duration::ZERO,
        })
    );
    for bad in [
        &["--max-connection-age-s", "0"][..],
        &["--max-connection-age-s=-5"],
        &["--max-connection-age-s", "NaN"],
        &["--max-connection-age-s", "1e30"],
        &["--max-connection-age-grace-s=-1"],
        &["--max-connection-age-grace-s", "NaN"],
    ] {
        let args = [&base[..], bad].concat();
        let err = merge_err(&args, "");
        assert!(err.contains("--max-connection-age"), "{bad:?}: {err}");
    }
}

#[test]
fn pacing_is_on_by_default_and_turned_off_by_its_key() {
    let base = ["--model", "m", "--plaintext"];
    assert_eq!(
        merge(&base, "").unwrap().pacing_max_interval,
        Some(Duration::from_millis(300))
    );
    let c = merge(
        &[&base[..], &["--pacing-max-interval-ms", "500"]].concat(),
        "",
    )
    .unwrap();
    assert_eq!(c.pacing_max_interval, Some(Duration::from_millis(500)));
    assert_eq!(
        merge(&base, "pacing = false\n")
            .unwrap()
            .pacing_max_interval,
        None
    );
    // The flag wins over the file.
    let c = merge(
        &[&base[..], &["--pacing", "true"]].concat(),
        "pacing = false\n",
    )
    .unwrap();
    assert!(c.pacing_max_interval.is_some());
    for bad in ["0", "0.5", "-1", "NaN", "1e30", "inf"] {
        let flag = format!("--pacing-max-interval-ms={bad}");
        let args = [&base[..], &[flag.as_str()]].concat();
        let err = merge_err(&args, "");
        assert!(err.contains("--pacing-max-interval-ms"), "{bad}: {err}");
    }
}

#[test]
fn flags_win_over_the_file_and_defaults_fill_the_rest() {
    let file = "model = \"/m\"\nmax_batch = 8\nmax_wait_ms = 5.0\nworkers = 3\nlisten = \"127.0.0.1:7000\"\n";
    let c = merge(&["--max-batch", "32", "--steps", "4", "--plaintext"], file).unwrap();
    assert_eq!(c.model, PathBuf::from("/m"));
    assert_eq!(
        (c.max_batch, c.max_wait, c.workers, c.steps),
        (32, Duration::from_millis(5), 3, Some(4))
    );
    assert_eq!(c.listen, "127.0.0.1:7000".parse::<SocketAddr>().unwrap());
    assert_eq!(c.metrics, DEFAULT_METRICS);
    assert_eq!(
        (c.device, c.queue_capacity),
        (Device::Cpu, 32 * 3 * QUEUE_BATCHES_PER_WORKER)
    );
    // Unset, as many requests decode JPEG at once as there are cores; a file value wins, 0 is 1.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    assert_eq!(c.decode_threads, cores);
    let c = merge(&["--plaintext"], "model = \"/m\"\ndecode_threads = 3\n").unwrap();
    assert_eq!(c.decode_threads, 3);
    let c = merge(&["--plaintext"], "model = \"/m\"\ndecode_threads = 0\n").unwrap();
    assert_eq!(c.decode_threads, 1);
}

#[test]
fn the_environment_wins_over_the_file_and_flags_win_over_the_environment() {
    let file = "model = \"/m\"\nplaintext = true\nmax_batch = 8\nworkers = 3\nsteps = 5\n";
    let env = [
        ("ABP_SERVER_MAX_BATCH", "12"),
        ("ABP_SERVER_WORKERS", "4"),
        ("ABP_SERVER_LISTEN", "127.0.0.1:7001"),
        ("ABP_SERVER_DEVICE", "cuda"),
        ("ABP_SERVER_MAX_REQUEST_BYTES", "2048"),
        ("ABP_SERVER_LOG_FORMAT", "json"),
        // Not the server's prefix: ignored (the client's systemd unit sets ABP_SERVER).
        ("ABP_SERVER", "https://x:50051"),
    ];
    let s = load(cli(&[]), file, &env).unwrap();
    assert_eq!(
        (
            s.max_batch,
            s.workers,
            s.steps,
            s.device,
            s.max_message_bytes
        ),
        (12, 4, Some(5), Device::Cuda, 2048)
    );
    assert_eq!(s.listen, "127.0.0.1:7001".parse::<SocketAddr>().unwrap());
    assert_eq!(s.log_format, abp_logging::LogFormat::Json);
    let s = load(
        cli(&[
            "--max-batch",
            "20",
            "--device",
            "cpu",
            "--max-message-bytes",
            "99",
        ]),
        file,
        &env,
    )
    .unwrap();
    assert_eq!(
        (s.max_batch, s.workers, s.device, s.max_message_bytes),
        (20, 4, Device::Cpu, 99)
    );
    // Nothing set anywhere: exactly the defaults.
    assert_eq!(load(cli(&[]), "", &[]).unwrap(), Settings::default());
}

#[test]
fn unknown_or_mistyped_keys_name_their_source_and_the_valid_keys() {
    let err = load(cli(&[]), "", &[("ABP_SERVER_MAX_BACTH", "8")])
        .unwrap_err()
        .to_string();
    assert!(err.contains("ABP_SERVER_MAX_BACTH"), "{err}");
    assert!(err.contains("ABP_SERVER_MAX_BATCH"), "{err}");
    let err = load(cli(&[]), "max_bacth = 8\n", &[])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("server.toml") && err.contains("`max_batch`"),
        "{err}"
    );
    let err = load(cli(&[]), "", &[("ABP_SERVER_MAX_BATCH", "many")])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ABP_SERVER_MAX_BATCH") && err.contains("environment"),
        "{err}"
    );
    let err = load(cli(&[]), "listen = \"nowhere\"\n", &[])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("\"listen\"") && err.contains("server.toml"),
        "{err}"
    );
}

#[test]
fn printed_config_reads_back_as_the_same_settings() {
    let env = [("ABP_SERVER_WORKERS", "3"), ("ABP_SERVER_TENSORRT", "true")];
    let args = [
        "--model",
        "models/oracle",
        "--plaintext",
        "--max-wait-ms",
        "2.5",
        "--steps",
        "4",
        "--device",
        "cuda",
        "--max-requests-per-second-per-client",
        "120",
    ];
    let s = load(
        cli(&args),
        "queue_capacity = 7\nmax_request_bytes = 4096\n",
        &env,
    )
    .unwrap();
    let text = abp_config::to_toml(&s).unwrap();
    assert!(text.contains("max_message_bytes = 4096"), "{text}");
    let back = load(cli(&[]), &text, &[]).unwrap();
    assert_eq!(back, s);
    // The defaults print and read back too.
    let text = abp_config::to_toml(&Settings::default()).unwrap();
    assert_eq!(load(cli(&[]), &text, &[]).unwrap(), Settings::default());
}

#[test]
fn help_shows_the_defaults_from_the_settings() {
    let help = abp_config::try_parse_flags_from::<Cli, Settings, _, _>(["abp-server", "--help"])
        .unwrap_err()
        .to_string();
    for want in [
        "[default: 0.0.0.0:50051]",
        "[default: 0.0.0.0:9464]",
        "[default: cpu]",
        "[default: 16]",
        "[default: 16777216]",
        "[default: 4096]",
        "[default: 1024]",
        "[default: 60]",
        "[default: 10]",
        "[default: 30]",
        "[default: text]",
    ] {
        assert!(help.contains(want), "{want}: {help}");
    }
    assert!(help.contains("--print-config"), "{help}");
    // Every flag but --config and --print-config is a settings key.
    let keys = abp_config::keys::<Settings>();
    use clap::CommandFactory as _;
    for arg in Cli::command().get_arguments() {
        let id = arg.get_id().as_str();
        assert!(
            keys.contains(&id) || ["config", "print_config"].contains(&id),
            "{id}"
        );
    }
}

#[test]
fn every_flag_parses() {
    let c = cli(&[
        "--model",
        "m",
        "--listen",
        "127.0.0.1:0",
        "--metrics",
        "127.0.0.1:0",
        "--device",
        "cuda",
        "--max-batch",
        "4",
        "--max-wait-ms",
        "0.5",
        "--steps",
        "7",
        "--config",
        "c.toml",
        "--ort-lib",
        "/lib.so",
        "--tls-cert",
        "s.crt",
        "--tls-key",
        "s.key",
        "--tls-client-ca",
        "ca.crt",
        "--auth-tokens",
        "tokens",
        "--max-streams-per-client",
        "4",
        "--max-requests-per-second-per-client",
        "120",
        "--max-message-bytes",
        "1024",
    ]);
    assert_eq!(
        (
            c.max_streams_per_client,
            c.max_requests_per_second_per_client,
            c.max_message_bytes
        ),
        (Some(4), Some(120.0), Some(1024))
    );
    assert_eq!(c.config, Some(PathBuf::from("c.toml")));
    let merged = ServerConfig::from_settings(
        load(
            Cli {
                config: None,
                ..c.clone()
            },
            "",
            &[],
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(
        merged.tls,
        Some(TlsFiles {
            cert: "s.crt".into(),
            key: "s.key".into(),
            client_ca: Some("ca.crt".into())
        })
    );
    assert_eq!(merged.auth_tokens, Some(PathBuf::from("tokens")));
    assert_eq!(merged.max_request_bytes, 1024);
    assert_eq!(c.device, Some(Device::Cuda));
    assert_eq!(
        (c.max_batch, c.max_wait_ms, c.steps),
        (Some(4), Some(0.5), Some(7))
    );
}

#[test]
fn bad_values_are_refused() {
    assert!(merge_err(&[], "").contains("--model"));
    assert!(merge(&["--model", "m", "--max-batch", "0"], "").is_err());
    assert!(merge(&["--model", "m", "--max-wait-ms", "5000"], "").is_err());
    assert!(merge(&["--model", "m"], "modle = \"x\"").is_err());
}

#[test]
fn no_tls_without_plaintext_is_refused_with_one_line() {
    assert_eq!(merge_err(&["--model", "m"], ""), NO_TLS_MESSAGE);
    assert!(!NO_TLS_MESSAGE.contains('\n'));
    assert!(merge_err(&["--model", "m", "--tls-cert", "c"], "").contains("--tls-key"));
    assert!(
        merge_err(
            &["--model", "m", "--plaintext", "--tls-client-ca", "ca"],
            ""
        )
        .contains("needs --tls-cert")
    );
    assert!(
        merge_err(
            &[
                "--model",
                "m",
                "--plaintext",
                "--tls-cert",
                "c",
                "--tls-key",
                "k"
            ],
            ""
        )
        .contains("contradicts")
    );
    assert!(
        merge_err(
            &[
                "--model",
                "m",
                "--plaintext",
                "--max-streams-per-client",
                "0"
            ],
            ""
        )
        .contains("at least 1")
    );
    assert!(
        merge_err(
            &[
                "--model",
                "m",
                "--plaintext",
                "--max-requests-per-second-per-client",
                "0"
            ],
            ""
        )
        .contains("positive")
    );
}

#[test]
fn security_keys_come_from_the_file_and_flags_win() {
    let file = "model = \"m\"\ntls_cert = \"f.crt\"\ntls_key = \"f.key\"\nauth_tokens = \"f.tokens\"\n\
         max_streams_per_client = 2\nmax_requests_per_second_per_client = 10.0\nmax_message_bytes = 4096\n";
    let c = merge(
        &["--tls-cert", "c.crt", "--max-streams-per-client", "8"],
        file,
    )
    .unwrap();
    assert_eq!(
        c.tls,
        Some(TlsFiles {
            cert: "c.crt".into(),
            key: "f.key".into(),
            client_ca: None
        })
    );
    assert_eq!(
        (
            c.max_streams_per_client,
            c.max_requests_per_second_per_client
        ),
        (Some(8), Some(10.0))
    );
    assert_eq!(
        (c.auth_tokens, c.max_request_bytes),
        (Some(PathBuf::from("f.tokens")), 4096)
    );
    // The flag wins over both file keys of the one message limit.
    let c = merge(&["--max-message-bytes", "100"], file).unwrap();
    assert_eq!(c.max_request_bytes, 100);
    let c = merge(
        &["--max-message-bytes", "100"],
        "model = \"m\"\nplaintext = true\nmax_request_bytes = 777\n",
    )
    .unwrap();
    assert_eq!(c.max_request_bytes, 100);
    // The old key alone still sets it; both disagreeing is an error.
    let c = merge(
        &["--model", "m", "--plaintext"],
        "max_request_bytes = 777\n",
    )
    .unwrap();
    assert_eq!(c.max_request_bytes, 777);
    assert!(
        merge_err(
            &["--model", "m", "--plaintext"],
            "max_request_bytes = 1\nmax_message_bytes = 2\n"
        )
        .contains("disagree")
    );
    let c = merge(&["--model", "m"], "plaintext = true\n").unwrap();
    assert_eq!(c.tls, None);
}

#[test]
fn per_core_settings_are_bounded_by_the_cores_and_refused_in_one_line() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_core = cores * THREADS_PER_CORE_LIMIT;
    let base = ["--model", "m", "--plaintext"];
    // At the bounds: accepted.
    let file =
        format!("workers = {per_core}\nintra_threads = {cores}\ndecode_threads = {per_core}\n");
    let c = merge(&base, &file).unwrap();
    assert_eq!(
        (c.workers, c.intra_threads, c.decode_threads),
        (per_core, cores, per_core)
    );
    // The 100000 workers (1.98 GB before listening), and one past each bound.
    for (file, names) in [
        ("workers = 100000\n".to_owned(), "workers 100000"),
        (format!("workers = {}\n", per_core + 1), "workers"),
        ("workers = 0\n".to_owned(), "workers 0"),
        (format!("intra_threads = {}\n", cores + 1), "intra_threads"),
        ("intra_threads = 0\n".to_owned(), "intra_threads 0"),
        (
            format!("decode_threads = {}\n", per_core + 1),
            "decode_threads",
        ),
    ] {
        let e = merge_err(&base, &file);
        assert!(e.starts_with(names), "{file:?}: {e}");
        assert!(!e.contains('\n'), "{e}");
    }
}

#[test]
fn absurd_numeric_settings_are_refused_with_their_bounds() {
    let base = ["--model", "m", "--plaintext"];
    for (bad, flag) in [
        (&["--max-wait-ms", "NaN"][..], "--max-wait-ms"),
        (&["--noise-scale", "NaN"], "--noise-scale"),
        (&["--noise-scale", "1.5"], "--noise-scale"),
        (&["--noise-scale=-0.1"], "--noise-scale"),
        (&["--max-wait-ms", "1e9"], "--max-wait-ms"),
        (&["--max-batch", "1000000"], "--max-batch"),
        (&["--max-message-bytes", "0"], "--max-message-bytes"),
        (
            &["--max-message-bytes", "1073741825"],
            "--max-message-bytes",
        ),
        (&["--range-margin", "NaN"], "--range-margin"),
        (&["--range-margin", "1e308"], "--range-margin"),
        (&["--range-margin=-1"], "--range-margin"),
        (
            &["--max-body-bytes-in-flight", "1000"],
            "--max-body-bytes-in-flight",
        ),
        (
            &["--max-body-bytes-in-flight", "100000000000000"],
            "--max-body-bytes-in-flight",
        ),
        (
            &["--max-concurrent-streams-per-connection", "0"],
            "--max-concurrent-streams-per-connection",
        ),
        (
            &["--max-concurrent-streams-per-connection", "4000000000"],
            "--max-concurrent-streams-per-connection",
        ),
        (
            &["--max-streams-per-client", "0"],
            "--max-streams-per-client",
        ),
        (
            &["--max-requests-per-second-per-client", "NaN"],
            "--max-requests-per-second-per-client",
        ),
    ] {
        let e = merge_err(&[&base[..], bad].concat(), "");
        assert!(e.starts_with(flag), "{bad:?}: {e}");
        assert!(!e.contains('\n'), "{e}");
    }
    for (file, key) in [
        ("queue_capacity = 1000000000\n", "queue_capacity"),
        ("drain_timeout_s = nan\n", "drain_timeout_s"),
        // Duration::from_secs_f64 panics on this one.
        ("drain_timeout_s = 1e300\n", "drain_timeout_s"),
        ("drain_timeout_s = -1.0\n", "drain_timeout_s"),
    ] {
        let e = merge_err(&base, file);
        assert!(e.starts_with(key), "{file:?}: {e}");
    }
    // A 16 MiB message needs a budget of at least one connection's share: two such messages.
    let share = 2 * (DEFAULT_MAX_REQUEST_BYTES + 5);
    let at_share = share.to_string();
    let c = merge(
        &[&base[..], &["--max-body-bytes-in-flight", &at_share]].concat(),
        "",
    )
    .unwrap();
    assert_eq!(c.max_body_bytes_in_flight, share);
    let below = (share - 1).to_string();
    assert!(
        merge(
            &[&base[..], &["--max-body-bytes-in-flight", &below]].concat(),
            ""
        )
        .is_err()
    );
}

#[test]
fn memory_limits_per_peer_have_defaults_and_the_stream_limit_default_is_for_named_clients() {
    let base = ["--model", "m", "--plaintext"];
    let c = merge(&base, "").unwrap();
    assert_eq!(
        (
            c.max_streams_per_client,
            c.max_streams_per_address,
            c.max_concurrent_streams_per_connection,
            c.max_body_bytes_in_flight
        ),
        (Some(8), None, 32, 256 * 1024 * 1024)
    );
    // Given explicitly, the stream limit applies to every client, named or not.
    let file = "max_streams_per_client = 3\nmax_concurrent_streams_per_connection = 10\n\
                max_body_bytes_in_flight = 1073741824\n";
    let c = merge(&base, file).unwrap();
    assert_eq!(
        (
            c.max_streams_per_client,
            c.max_streams_per_address,
            c.max_concurrent_streams_per_connection,
            c.max_body_bytes_in_flight
        ),
        (Some(3), Some(3), 10, 1 << 30)
    );
}

#[test]
fn the_readme_table_documents_every_key_and_no_other() {
    let rows = abp_config::documented_rows(include_str!("../../README.md"));
    let mut documented: Vec<String> = rows.iter().flat_map(|r| r.keys.clone()).collect();
    let mut keys: Vec<String> = abp_config::keys::<Settings>()
        .into_iter()
        .map(str::to_owned)
        .collect();
    // The older name of `max_message_bytes` has its own row.
    keys.push("max_request_bytes".to_owned());
    documented.sort();
    keys.sort();
    assert_eq!(
        documented, keys,
        "server/README.md's key table and Settings"
    );
    // Each row names its keys' variables and exactly the flags of its keys.
    use clap::CommandFactory as _;
    let cmd = Cli::command();
    for row in &rows {
        assert_eq!(row.env, row.env_vars(ENV_PREFIX), "{row:?}");
        let flags: Vec<String> = cmd
            .get_arguments()
            .filter(|a| row.keys.iter().any(|k| a.get_id() == k.as_str()))
            .filter_map(|a| a.get_long().map(|l| format!("--{l}")))
            .collect();
        assert_eq!(row.flags, flags, "{row:?}");
    }
}

#[test]
fn cuda_graph_is_refused_where_it_cannot_run_in_one_line() {
    let base = ["--model", "m", "--plaintext", "--cuda-graph"];
    // The default device is the CPU.
    assert_eq!(merge_err(&base, ""), CUDA_GRAPH_CPU_MESSAGE);
    let cuda: Vec<&str> = base.iter().copied().chain(["--device", "cuda"]).collect();
    for layout in ["auto", "per-step", "hoisted"] {
        let args: Vec<&str> = cuda.iter().copied().chain(["--layout", layout]).collect();
        let msg = merge_err(&args, "");
        assert!(
            msg.starts_with(&format!(
                "--cuda-graph needs --layout unrolled (got {layout}):"
            )),
            "{msg}"
        );
        assert!(!msg.contains('\n'));
    }
    let unrolled: Vec<&str> = cuda
        .iter()
        .copied()
        .chain(["--layout", "unrolled"])
        .collect();
    assert_eq!(
        merge_err(&unrolled, "io_binding = false"),
        "--cuda-graph needs io_binding = true: the graph's fixed input addresses are the bound buffers"
    );
    let c = merge(&unrolled, "").unwrap();
    assert!(c.cuda_graph && c.io_binding);
    // Off by default; io_binding on by default on CUDA only, and a file key.
    let c = merge(&["--model", "m", "--plaintext"], "").unwrap();
    assert!(!c.cuda_graph && !c.io_binding);
    let c = merge(&["--model", "m", "--plaintext"], "io_binding = true").unwrap();
    assert!(c.io_binding);
    let c = merge(&["--model", "m", "--plaintext", "--device", "cuda"], "").unwrap();
    assert!(c.io_binding && !c.cuda_graph);
    let c = merge(&["--model", "m", "--plaintext"], "io_binding = false").unwrap();
    assert!(!c.cuda_graph && !c.io_binding);
}
