//! `cannula recover FILE.mcap.partial`: rewrite a recording left by a crash into a valid,
//! indexed MCAP file and say how many messages were kept per topic and what was lost.

use std::path::PathBuf;

use crate::record::recover;

#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The unfinished recording (normally `runs/NAME.mcap.partial`).
    pub input: PathBuf,
    /// Where to write the recovered file (default: the input without `.partial`).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
}

pub fn run(args: RecoverArgs) -> anyhow::Result<()> {
    let output = args
        .output
        .unwrap_or_else(|| recover::default_output(&args.input));
    let report = recover::recover(&args.input, &output)?;
    print!("{report}");
    Ok(())
}
