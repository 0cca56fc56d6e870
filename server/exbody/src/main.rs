//! `exbody`: the teleoperation and visualization server for the Unitree G1.

use exbody::{bench, cli, eval, fidelity, motion_cli, replay, session};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "exbody", version, about = "ExBody2-style teleoperation server for the Unitree G1: motion in over zenoh, rapier twin, rerun viewer")]
struct Cli {
    #[command(flatten)]
    zenoh: cli::ZenohArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a live session: sources → retargeting → controller → twin → viewers and recording.
    Serve(session::ServeArgs),
    /// Replay a recorded session through the same loop (bit-exact check, or counterfactual).
    Replay(replay::ReplayArgs),
    /// Manage recordings: list, inspect, trim, export to .rrd.
    #[command(subcommand)]
    Recordings(replay::RecordingsCommand),
    /// Benchmark the twin against MuJoCo on the same G1 (prints a markdown table).
    Bench(bench::BenchArgs),
    /// Run a policy in the twin and in MuJoCo on the same scenarios (prints a markdown table).
    Fidelity(fidelity::FidelityArgs),
    /// The ExBody2 tracking protocol: a tracking policy on motion clips in the twin and in
    /// MuJoCo (E_vel, MPKPE, MPJPE, falls); writes policies/TRACKING.md-style tables.
    Eval(eval::EvalArgs),
    /// Motion files: import, retarget onto the G1 (motion library), inspect in rerun.
    #[command(subcommand)]
    Motion(motion_cli::MotionCommand),
}

/// Log lines queued for the writer thread at most.
const LOG_QUEUE_LINES: usize = 16_384;

fn main() -> std::process::ExitCode {
    // Log lines go through a bounded channel to a writer thread, so a tick that logs never
    // waits for stderr (a slow terminal or pipe); a full channel drops lines rather than block.
    // The guard flushes what is queued when main returns.
    let (log_writer, log_guard) = tracing_appender::non_blocking::NonBlockingBuilder::default()
        .lossy(true)
        .buffered_lines_limit(LOG_QUEUE_LINES)
        .thread_name("log-writer")
        .finish(std::io::stderr());
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,re_=warn,re_log_encoding::rrd::file_sink=error")),
        )
        .with_writer(log_writer)
        .init();
    let cli = Cli::parse();
    if let Command::Motion(cmd) = &cli.command
        && cmd.only_prints()
    {
        // Rust ignores SIGPIPE, so printing into a closed pipe (`exbody motion import ... |
        // head`) would panic; a command that only prints ends quietly instead, as `ls` does.
        // Not for commands that serve or talk to child processes: a broken pipe there is an
        // error to report, not a reason to die.
        // SAFETY: setting a signal disposition to its default before any thread is started.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let result = match &cli.command {
        Command::Serve(args) => session::serve(&cli.zenoh, args),
        Command::Bench(args) => bench::bench(args),
        Command::Fidelity(args) => fidelity::fidelity(args),
        Command::Eval(args) => eval::eval(args),
        Command::Replay(args) => replay::replay(&cli.zenoh, args),
        Command::Recordings(cmd) => replay::recordings(cmd),
        Command::Motion(cmd) => motion_cli::run(cmd),
    };
    // Every queued log line out before the final word.
    drop(log_guard);
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
