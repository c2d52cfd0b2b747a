use crate::cli::Global;
use crate::error::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args, _global: &Global) -> Result<()> {
    Err(Error::Invalid("infer: in progress".into()))
}
