//! `hilare report`.

use anyhow::Context;

use crate::cli::ReportCmd;
use crate::tools::report;

pub(super) fn run(cmd: ReportCmd) -> anyhow::Result<()> {
    let log = report::LogFiles::open(&cmd.files)?;
    let named = || {
        cmd.files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let robots = match &cmd.robot {
        Some(r) => vec![r.clone()],
        None => log
            .robots()
            .with_context(|| format!("cannot read {}", named()))?,
    };
    std::fs::create_dir_all(&cmd.out)
        .with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let mut all = Vec::new();
    for robot in &robots {
        for r in log.runs(robot, cmd.v_r_mm_s)? {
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
        named()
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
