//! `dtp dataset`: the JAAD samples as CSV (columns in `data::csv`).

use std::io::BufWriter;
use std::path::PathBuf;

use super::protocol::ProtocolArgs;
use crate::cli::Global;
use crate::data::atomic::{check_outputs, write_atomic};
use crate::data::csv::write_samples_csv;
use crate::data::splits::Split;
use crate::error::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub protocol: ProtocolArgs,

    /// Videos to export: train, val (needs --fold), test, all.
    #[arg(long, value_enum, default_value = "all")]
    pub split: Split,

    /// CSV file to write; `-` writes to standard output.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

pub fn run(args: Args, _global: &Global) -> Result<()> {
    if args.out.as_os_str() != "-" {
        check_outputs(&[("--out", &args.out)], &[("--jaad", &args.protocol.jaad)])?;
    }
    let loaded = args.protocol.load(args.split)?;
    let names = loaded.videos.as_slice();
    if args.out.as_os_str() == "-" {
        let stdout = std::io::stdout().lock();
        write_samples_csv(BufWriter::new(stdout), &loaded.samples, names, &loaded.cv)
            .map_err(|e| Error::io("<stdout>", e))?;
        return Ok(());
    }
    let mut csv = Vec::new();
    write_samples_csv(&mut csv, &loaded.samples, names, &loaded.cv)
        .map_err(|e| Error::io(&args.out, e))?;
    write_atomic(&args.out, &csv)?;
    eprintln!(
        "{}: {} samples, {} video(s), {} track(s)",
        args.out.display(),
        loaded.samples.len(),
        loaded.videos.len(),
        loaded.tracks
    );
    Ok(())
}
