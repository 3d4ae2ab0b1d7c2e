use anyhow::Result;
#[derive(Debug, clap::Args)]
pub struct StudyArgs {}
pub fn run(_a: &StudyArgs) -> Result<()> {
    anyhow::bail!("not yet")
}
