//! `depthfill` command line: parses arguments, sets the process-wide settings, runs the
//! command (see `cli`).

mod cli;

use std::process::ExitCode;

use clap::Parser;

use cli::{Cli, Exit};

fn main() -> ExitCode {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("depthfill=info,warn"));
    // Colour only for a person at a terminal (https://no-color.org).
    let colour = std::io::stderr().is_terminal()
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(colour)
        .with_target(false)
        .init();
    // Usage errors exit 1 like every other fatal error: exit 2 means "some frames skipped".
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                Exit::Fatal.into()
            } else {
                Exit::Success.into()
            };
        }
    };
    // Process-wide settings, made here before any thread starts (setting the environment
    // while other threads read it is undefined behaviour on some platforms).
    if let Some(n) = cli.threads {
        // Read by rayon's pool and candle's matrix products when they first run.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    // depthfill parallelises across hole regions, frames and stages; candle's element-wise
    // ops would otherwise spin a pool of their own beside rayon's.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    // Second-order gradients for the critics' gradient penalty (training only; inference
    // computes no gradients).
    std::env::set_var("CANDLE_GRAD_DO_NOT_DETACH", "1");
    match cli::dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            Exit::of_error(&e).into()
        }
    }
}
