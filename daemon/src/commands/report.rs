//! `hilare report`.

use anyhow::Context;

use crate::cli::ReportCmd;
use crate::tools::report;

pub(super) fn run(cmd: ReportCmd) -> anyhow::Result<()> {
    let bytes =
        std::fs::read(&cmd.file).with_context(|| format!("cannot read {}", cmd.file.display()))?;
    let robots = match &cmd.robot {
        Some(r) => vec![r.clone()],
        None => report::robots(&bytes)
            .with_context(|| format!("{} is not an MCAP file", cmd.file.display()))?,
    };
    std::fs::create_dir_all(&cmd.out)
        .with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let mut all = Vec::new();
    for robot in &robots {
        for r in report::runs(&bytes, robot, cmd.v_r_mm_s)? {
            let base = format!("{}-run{}", r.robot, r.run);
            std::fs::write(
                cmd.out.join(format!("{base}-path.svg")),
                report::path_svg(&r),
            )?;
            std::fs::write(
                cmd.out.join(format!("{base}-velocity.svg")),
                report::velocity_svg(&r),
            )?;
            all.push(r);
        }
    }
    anyhow::ensure!(
        !all.is_empty(),
        "no runs in {} (a run starts when a robot's state becomes running)",
        cmd.file.display()
    );
    if cmd.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        for r in &all {
            println!(
                "{} run {}: {} waypoints, {:.1} s, {}: average cross-track error {:.2} mm (max {:.2}), average velocity error {:.2} mm/s; figures in {}",
                r.robot, r.run, r.waypoints, r.duration_s, r.end_state, r.avg_cross_track_error_mm, r.max_cross_track_error_mm,
                r.avg_linear_velocity_error_mm_s, cmd.out.display()
            );
            if let Some(g) = &r.ground_truth {
                println!("  {}", report::ground_truth_line(g));
            }
            if let Some(p) = report::paper_line(r) {
                println!("  {p}");
            }
        }
    }
    Ok(())
}
