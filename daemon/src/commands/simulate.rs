//! `hilare simulate`.

use crate::cli::SimulateCmd;
use crate::tools::simulate;

pub(super) fn run(cmd: SimulateCmd) -> anyhow::Result<()> {
    let out = simulate::run(&simulate::SimulateArgs {
        waypoints: &cmd.waypoints,
        start: cmd.start,
        params: cmd.params.as_deref(),
        trace: cmd.trace.as_deref(),
        slip: cmd.slip,
        noise: cmd.noise,
        seed: cmd.seed,
        wheel_diameter_mm: cmd.wheel_diameter_mm,
        axle_mm: cmd.axle_mm,
    })?;
    if cmd.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{}", simulate::summary(&out));
    }
    Ok(())
}
