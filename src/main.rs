//! The `bicmp` command line. Thin: parses arguments and calls the library.
//! Every failure prints one line `error: <message>` and exits with status 1.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bicmp",
    version,
    about = "Bi-CMPStereo event-frame stereo on any GPU (WGSL) or the CPU"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Placeholder until the engine lands.
    Version,
    /// Event files: info, convert, represent.
    #[command(subcommand)]
    Events(bicmp::events::cli::EventsCmd),
    /// Frames: warp a left frame into the left event camera.
    #[command(subcommand)]
    Frame(bicmp::io::frame_cli::FrameCmd),
}

fn run(cli: Cli) -> bicmp::Result<()> {
    match cli.cmd {
        Cmd::Version => {
            println!("bicmp {}", env!("CARGO_PKG_VERSION"));
            Ok(())
        }
        Cmd::Events(c) => bicmp::events::cli::run(c),
        Cmd::Frame(c) => bicmp::io::frame_cli::run(c),
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
