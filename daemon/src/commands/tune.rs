//! `hilare tune`.

use anyhow::Context;

use crate::cli::TuneCmd;
use crate::tools::simulate;

pub(super) fn run(cmd: TuneCmd) -> anyhow::Result<()> {
    let (waypoints, base) = simulate::load_plan(&cmd.waypoints, None)?;
    let cfg = crate::tools::tune::TuneConfig {
        waypoints,
        start: cmd.start,
        base,
        evaluations: cmd.evaluations,
        archive: cmd.archive.max(1),
        particles: cmd.particles.max(2),
        seed: cmd.seed,
    };
    // A run takes seconds to minutes.
    let bar = super::progress_bar(
        cmd.json,
        cfg.evaluations as u64,
        "{bar:40} {pos}/{len} evaluations {elapsed_precise} (about {eta} left)",
    );
    let r = crate::tools::tune::tune_with_progress(&cfg, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    let r = r?;
    std::fs::create_dir_all(&cmd.out)
        .with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let write = |name: &str, text: String| -> anyhow::Result<()> {
        let p = cmd.out.join(name);
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))
    };
    write("front.json", serde_json::to_string_pretty(&r.front)?)?;
    write("front.csv", crate::tools::tune::front_csv(&r.front)?)?;
    write("front.svg", crate::tools::tune::front_svg(&r))?;
    let c = &r.chosen;
    let params = serde_json::json!({ "params": {
        "k1": c.k1, "k2": c.k2, "k3": c.k3, "v_max_mm_s": c.v_max_mm_s, "omega_max_rad_s": c.omega_max_rad_s
    }});
    write("params.json", serde_json::to_string_pretty(&params)?)?;
    if cmd.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "tune: {} evaluations in {:.1} s; front of {} points written to {}",
            r.evaluations,
            r.elapsed_s,
            r.front.len(),
            cmd.out.display()
        );
        let show = |name: &str, p: &crate::tools::tune::Point| {
            println!(
                "  {name:<8} k1 {:.4} k2 {:.4} k3 {:.4} v_max {:.1} mm/s ω_max {:.3} rad/s: cross-track {:.2} mm, velocity error {:.2} mm/s",
                p.k1, p.k2, p.k3, p.v_max_mm_s, p.omega_max_rad_s, p.avg_cross_track_error_mm, p.avg_linear_velocity_error_mm_s
            )
        };
        show("paper", &r.paper_point);
        show("chosen", &r.chosen);
        if let (Some(a), Some(b)) = (r.front.first(), r.front.last()) {
            show("min XTE", a);
            show("min verr", b);
        }
    }
    Ok(())
}
