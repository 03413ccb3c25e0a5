//! `abp-client`: drive a robot from an ABPolicy server (`run`), or check an AgileX Piper (`piper check`).
//! The load tester is its own binary, `abp-loadtest`.

use std::io::{IsTerminal, Write};

use abp_client::SessionBuilder;
use abp_client::config::{
    Cli, Command, ENV_PREFIX, PiperCommand, RunArgs, check_writable, resolve,
};
use abp_logging::LineKind;
use abp_piper::PiperConfig;
use anyhow::Context;

fn main() -> std::process::ExitCode {
    let cli = Cli::parse_documented();
    abp_logging::init(cli.log_format, "info");
    let result = match cli.command {
        Command::Run(args) => run(&args),
        Command::Piper {
            command: PiperCommand::Check { can },
        } => piper_check(&can),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            abp_logging::fatal(&format!(
                "abp-client: {}",
                abp_logging::error_chain(e.as_ref())
            ));
            std::process::ExitCode::FAILURE
        }
    }
}

fn piper_check(can: &str) -> anyhow::Result<std::process::ExitCode> {
    let report = abp_piper::check(&PiperConfig::new(can))
        .with_context(|| format!("piper check on {can}"))?;
    println!("{report}");
    Ok(std::process::ExitCode::SUCCESS)
}

fn run(args: &RunArgs) -> anyhow::Result<std::process::ExitCode> {
    let settings = args.settings()?;
    if args.print_config {
        print!(
            "# abp-client run effective configuration: defaults < --config file < {ENV_PREFIX}* environment < flags\n\
             # Exit status 0: every setting passes the checks the run makes before connecting. Checked only when\n\
             # the run starts: the served model (execute_horizon and [merge] n_free against it, extras, cameras),\n\
             # the camera devices, the TLS and token files, and that record/report can be written.\n{}",
            abp_config::to_toml(&settings)?
        );
        // Still checked, so that exit status 0 means the run would start with it.
        resolve(&settings)?;
        return Ok(std::process::ExitCode::SUCCESS);
    }
    let plan = resolve(&settings)?;
    // Before the server is contacted or the arm moves: an unwritable record or report used to be
    // found only after the run.
    if let Some(path) = &plan.session.record_csv {
        check_writable("record", path)?;
    }
    if let Some(path) = &plan.report {
        check_writable("report", path)?;
    }
    // Bound first: a taken port fails the run before the server is contacted or the arm moves.
    let metrics_listener = plan
        .metrics
        .map(abp_client::metrics::serve::bind)
        .transpose()?;
    // Two workers: the link and the gRPC transport; the control loop has its own thread.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-link")
        .build()
        .context("starting the tokio runtime")?;
    let report = runtime.block_on(async {
        // The robot opens on the session's clock (the control loop's) once the server has answered.
        let servers = std::sync::Arc::new(plan.transport.pool(&plan.session.server)?);
        let mut session = SessionBuilder::new(plan.session.clone())
            .servers(servers)
            .open_robot(|clock| plan.robot.open(clock))
            .start()
            .await?;
        if let Some(listener) = metrics_listener {
            let addr = session.serve_metrics(listener)?;
            println!("{}{addr}", abp_client::metrics::METRICS_ADDR_LINE);
            let _ = std::io::stdout().flush();
        }
        let spec = session.spec();
        let banner = format!(
            "abp-client: {} {} from {} (D = {}, N = {}, P = {}, H = {}, {} Hz), {} {}",
            spec.name,
            spec.version,
            plan.session.server,
            spec.action_dim,
            spec.num_control_points,
            spec.history_steps,
            spec.horizon_steps,
            spec.control_rate_hz,
            plan.session.mode.as_str(),
            plan.session.merge.mode().as_str()
        );
        abp_logging::operator_line(LineKind::Banner, &banner);
        // A terminal gets the status rewritten in place, except in JSON: one record a line there.
        let tty = std::io::stderr().is_terminal() && !abp_logging::is_json();
        let mut ticker = plan.status_interval.map(tokio::time::interval);
        let ctrl_c = tokio::signal::ctrl_c();
        tokio::pin!(ctrl_c);
        let mut stopping = false;
        while !session.is_finished() {
            tokio::select! {
                r = &mut ctrl_c, if !stopping => {
                    if r.is_ok() {
                        if tty {
                            eprintln!();
                        }
                        abp_logging::operator_line(LineKind::Notice, "abp-client: stopping (Ctrl-C)");
                    }
                    session.stop();
                    stopping = true;
                }
                () = async {
                    match ticker.as_mut() {
                        Some(t) => { t.tick().await; }
                        None => tokio::time::sleep(std::time::Duration::from_millis(100)).await,
                    }
                } => {
                    if plan.status_interval.is_some() {
                        let line = session.status();
                        if tty {
                            eprint!("\r{line}");
                        } else {
                            abp_logging::operator_line(LineKind::Status, &line.to_string());
                        }
                        let _ = std::io::stderr().flush();
                    }
                }
            }
        }
        if tty && plan.status_interval.is_some() {
            eprintln!();
        }
        anyhow::Ok(session.finish().await?)
    })?;
    println!("{}", report.summary());
    if let Some(path) = &plan.report {
        let json = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, json)
            .with_context(|| format!("writing the report to {}", path.display()))?;
        abp_logging::operator_line(
            LineKind::Report,
            &format!("abp-client: report written to {}", path.display()),
        );
    }
    if let Some(e) = &report.error {
        abp_logging::fatal(&format!("abp-client: the run ended early: {e}"));
        return Ok(std::process::ExitCode::FAILURE);
    }
    Ok(std::process::ExitCode::SUCCESS)
}
