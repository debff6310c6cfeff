//! `cannula sim ...`: simulated CiA 402 drives on a CAN bus.

#[derive(Debug, clap::Args)]
pub struct SimArgs {}

pub fn run(_args: SimArgs) -> anyhow::Result<()> {
    anyhow::bail!("cannula sim is not built yet")
}
