//! `cannula kin ...`: forward and inverse kinematics and the design check as JSON lines.

#[derive(Debug, clap::Args)]
pub struct KinArgs {}

pub fn run(_args: KinArgs) -> anyhow::Result<()> {
    anyhow::bail!("cannula kin is not built yet")
}
