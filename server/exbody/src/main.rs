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

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,re_=warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Serve(args) => session::serve(&cli.zenoh, args),
        Command::Bench(args) => bench::bench(args),
        Command::Fidelity(args) => fidelity::fidelity(args),
        Command::Eval(args) => eval::eval(args),
        Command::Replay(args) => replay::replay(&cli.zenoh, args),
        Command::Recordings(cmd) => replay::recordings(cmd),
        Command::Motion(cmd) => motion_cli::run(cmd),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
