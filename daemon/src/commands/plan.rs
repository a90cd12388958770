//! `hilare plan`.

use anyhow::Context;

use crate::cli::PlanCmd;
use crate::tools::prm;

pub(super) fn run(cmd: PlanCmd) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&cmd.arena)
        .with_context(|| format!("cannot read {}", cmd.arena.display()))?;
    let arena: prm::Arena = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid arena file", cmd.arena.display()))?;
    let path = prm::plan(
        &arena,
        &prm::PlanQuery {
            from: cmd.from,
            to: cmd.to,
            seed: cmd.seed,
            samples: cmd.samples,
            spacing_mm: cmd.spacing_mm,
        },
    )?;
    if cmd.json {
        println!("{}", serde_json::to_string_pretty(&path)?);
    } else {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "waypoints": path.waypoints }))?
        );
    }
    Ok(())
}
