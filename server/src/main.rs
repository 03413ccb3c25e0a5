//! `abp-server`: the ABPolicy gRPC policy server. See `abp_server` for the parts.

use anyhow::Context as _;

use abp_server::app;
use abp_server::config::{Cli, ServerConfig, Settings};

/// Log filter when `RUST_LOG` is unset: our info, ONNX Runtime's warnings only.
const DEFAULT_LOG_FILTER: &str = "info,ort=warn";

fn main() -> std::process::ExitCode {
    let cli: Cli = abp_config::parse_flags::<Cli, Settings>();
    match run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // A failure before the settings were read (a config file it cannot parse) still answers
            // in the format the command line or the environment asked for.
            if !abp_logging::is_initialized() {
                let env_var = format!("{}LOG_FORMAT", abp_server::config::ENV_PREFIX);
                abp_logging::init(abp_logging::format_hint(&env_var), DEFAULT_LOG_FILTER);
            }
            abp_logging::fatal(&format!(
                "abp-server: error: {}",
                abp_logging::error_chain(e.as_ref())
            ));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let settings = Settings::load(cli)?;
    if cli.print_config {
        print!(
            "# abp-server effective configuration: defaults < --config file < {}* environment < flags\n{}",
            abp_server::config::ENV_PREFIX,
            abp_config::to_toml(&settings)?
        );
        // Still checked, so that exit status 0 means the server would start with it.
        ServerConfig::from_settings(settings)?;
        return Ok(());
    }
    abp_logging::init(settings.log_format, DEFAULT_LOG_FILTER);
    let config = ServerConfig::from_settings(settings)?;
    let prepared = app::prepare(config)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("abp-io")
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(async {
        let signal = shutdown_signal()?;
        app::serve(prepared, signal)
            .await
            .map_err(anyhow::Error::from)
    })
}

/// Resolves on SIGTERM or SIGINT.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
    })
}
