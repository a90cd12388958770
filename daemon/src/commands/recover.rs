//! `hilare recover`.

use crate::cli::RecoverCmd;

pub(super) fn run(cmd: RecoverCmd) -> anyhow::Result<()> {
    println!(
        "{}: {}",
        cmd.file.display(),
        crate::serve::mcap_log::recover_by_hand(&cmd.file)?
    );
    Ok(())
}
