//! `scvd`: the scv-stereo daemon and its offline commands.
//!
//! Parses the command line and dispatches to the library's commands (`scv_daemon::infer`,
//! `rectify`, `serve`, `demo`); installs the counting allocator the daemon's allocation
//! accounting reads ([`scv_daemon::alloc_count`]).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use scv_daemon::{alloc_count, demo, infer, rectify, serve};

#[global_allocator]
static GLOBAL: alloc_count::CountingAllocator = alloc_count::CountingAllocator;

/// Low-latency SCV-Stereo depth service over iceoryx2 shared memory.
#[derive(Debug, Parser)]
#[command(name = "scvd", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Compute the disparity of one rectified stereo pair from image files.
    Infer(infer::InferArgs),
    /// Undistort and rectify one raw stereo pair with a calibration, into image files.
    Rectify(rectify::RectifyArgs),
    /// Serve stereo streams over iceoryx2 shared memory.
    Serve(serve::ServeArgs),
    /// Start the daemon with the shipped model and a synthetic moving stereo
    /// camera, and print live per-frame latency and error.
    Demo(demo::DemoArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.command, Command::Serve(_) | Command::Demo(_)) {
        scv_client::signals::install();
    }
    let result = match cli.command {
        Command::Infer(args) => infer::run(args),
        Command::Rectify(args) => rectify::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Demo(args) => demo::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("scvd: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
