use std::io::Write;

use clap::Parser;

fn main() {
    // Before any thread starts: it may set an environment variable.
    dtp::engine::quiet_vulkan_layers();
    let cli = dtp::cli::Cli::parse();
    init_logging(cli.verbose);
    if let Err(e) = dtp::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

/// One style for every message on stderr, as dtp's own `eprintln!`s write
/// them: `warning: ...`, `error: ...`. RUST_LOG still overrides the filter.
fn init_logging(verbose: u8) {
    let filter = match verbose {
        0 => "warn",
        1 => "warn,dtp=debug",
        _ => "debug",
    };
    dtp::data::ffmpeg_log::set_verbose(verbose > 0);
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(filter))
        .format(|buf, record| {
            let level = match record.level() {
                log::Level::Error => "error",
                log::Level::Warn => "warning",
                log::Level::Info => "info",
                log::Level::Debug => "debug",
                log::Level::Trace => "trace",
            };
            writeln!(buf, "{level}: {}", record.args())
        })
        .target(env_logger::Target::Pipe(Box::new(AboveTheBar(Vec::new()))))
        .init();
}

/// The logger's output, line by line above the progress bar when one shows.
struct AboveTheBar(Vec<u8>);

impl Write for AboveTheBar {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(b);
        while let Some(n) = self.0.iter().position(|&c| c == b'\n') {
            let line: Vec<u8> = self.0.drain(..=n).collect();
            dtp::data::progress::eprint_line(String::from_utf8_lossy(&line).trim_end());
        }
        Ok(b.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
