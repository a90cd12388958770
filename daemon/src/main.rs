//! The `hilare` command.

use std::io::{IsTerminal, Write};
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use hilare_daemon::bench;
use hilare_daemon::cli::{BenchCmd, Cli, Command, EmulateCmd, TuneCmd, UploadCmd};
use hilare_daemon::robot::emulate::{Emulator, EmulatorConfig, Pty};
use hilare_daemon::robot::link::{LinkOptions, SerialLink};
use hilare_daemon::serve::config::{ServeConfig, ServeFlags};
use hilare_daemon::tools::plan_file::PlanFile;
use hilare_daemon::tools::simulate;
use hilare_protocol::{plan_crc32, ControllerParams, HostMsg};

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Simulate(cmd) => {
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
        }
        Command::Emulate(cmd) => runtime()?.block_on(emulate(cmd))?,
        Command::Serve(cmd) => {
            init_tracing();
            let cfg = ServeConfig::resolve(&ServeFlags {
                config: cmd.config,
                listen: cmd.listen,
                log_dir: cmd.log_dir,
                robots: cmd.robots,
                emulated: cmd.emulated,
                token_file: cmd.token_file,
                env_token: std::env::var("HILARE_TOKEN").ok(),
                foxglove: cmd.foxglove,
                no_foxglove: cmd.no_foxglove,
            })?;
            runtime()?.block_on(hilare_daemon::serve::run(cfg))?;
        }
        Command::Upload(cmd) => runtime()?.block_on(upload(cmd))?,
        Command::Tune(cmd) => tune(cmd)?,
        Command::Recover(cmd) => println!(
            "{}: {}",
            cmd.file.display(),
            hilare_daemon::serve::mcap_log::recover_by_hand(&cmd.file)?
        ),
        Command::Report(cmd) => {
            let bytes = std::fs::read(&cmd.file)
                .with_context(|| format!("cannot read {}", cmd.file.display()))?;
            let robots = match &cmd.robot {
                Some(r) => vec![r.clone()],
                None => hilare_daemon::tools::report::robots(&bytes)
                    .with_context(|| format!("{} is not an MCAP file", cmd.file.display()))?,
            };
            std::fs::create_dir_all(&cmd.out)
                .with_context(|| format!("cannot create {}", cmd.out.display()))?;
            let mut all = Vec::new();
            for robot in &robots {
                for r in hilare_daemon::tools::report::runs(&bytes, robot, cmd.v_r_mm_s)? {
                    let base = format!("{}-run{}", r.robot, r.run);
                    std::fs::write(
                        cmd.out.join(format!("{base}-path.svg")),
                        hilare_daemon::tools::report::path_svg(&r),
                    )?;
                    std::fs::write(
                        cmd.out.join(format!("{base}-velocity.svg")),
                        hilare_daemon::tools::report::velocity_svg(&r),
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
                        println!("  {}", hilare_daemon::tools::report::ground_truth_line(g));
                    }
                }
                println!("{}", hilare_daemon::tools::report::PAPER_FIGURES);
            }
        }
        Command::Plan(cmd) => {
            let text = std::fs::read_to_string(&cmd.arena)
                .with_context(|| format!("cannot read {}", cmd.arena.display()))?;
            let arena: hilare_daemon::tools::prm::Arena = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a valid arena file", cmd.arena.display()))?;
            let path = hilare_daemon::tools::prm::plan(
                &arena,
                &hilare_daemon::tools::prm::PlanQuery {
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
                    serde_json::to_string_pretty(
                        &serde_json::json!({ "waypoints": path.waypoints })
                    )?
                );
            }
        }
        Command::Bench(BenchCmd::Sim { seconds, json }) => {
            let b = bench::sim(seconds)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "sim: {} rectangle runs, {:.0} simulated s in {:.2} wall s: {:.0} simulated s per wall s (one robot, one core{})",
                    b.runs,
                    b.simulated_s,
                    b.wall_s,
                    b.simulated_s_per_wall_s,
                    if b.optimized_build { "" } else { ", DEBUG build: use --release" }
                );
            }
        }
        Command::Bench(BenchCmd::Stock { rtt_ms, json }) => {
            let rows = bench::stock(&rtt_ms)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                println!(
                    "stock: the rectangle on an emulated stock robot, 115200 baud, virtual time"
                );
                for b in rows {
                    println!(
                        "  {:>3} ms round trip, {}: cross-track {:.2} mm, velocity error {:.2} mm/s, {:.2} s, {:.1} cycles/s, odometry {:.2} mm off at the end",
                        b.rtt_ms,
                        if b.depth > 1 { "pipelined     " } else { "stop-and-wait " },
                        b.avg_cross_track_error_mm,
                        b.avg_velocity_error_mm_s,
                        b.duration_s,
                        b.cycles_per_s,
                        b.final_odometry_error_mm
                    );
                }
            }
        }
        Command::Bench(BenchCmd::Serve {
            robots,
            seconds,
            clients,
            json,
        }) => {
            let b = runtime()?.block_on(bench::serve(robots, seconds, clients))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "serve: {} emulated robots at {:.1} Hz telemetry each: {:.0} % of one core streaming ({:.0} % in the emulated robots, {:.0} % in the daemon), {:.0} kB/s of MCAP, {} log items dropped",
                    b.robots,
                    b.telemetry_hz_per_robot,
                    b.cpu_percent_streaming,
                    b.cpu_percent_emulators,
                    b.cpu_percent_streaming - b.cpu_percent_emulators,
                    b.mcap_bytes_per_s / 1000.0,
                    b.log_items_dropped
                );
                println!(
                    "serve: HTTP GET /api/v1/robots/{{id}}, {} clients on loopback: {:.0} req/s, p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({:.0} % of one core)",
                    b.http_clients, b.http_requests_per_s, b.http_p50_ms, b.http_p90_ms, b.http_p99_ms, b.http_max_ms, b.cpu_percent_under_load
                );
            }
        }
        Command::Bench(BenchCmd::Stop {
            latency_ms,
            loss,
            runs,
            json,
        }) => {
            let b = bench::stop_under_upload(latency_ms, loss, runs)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                println!(
                    "stop: 4096-waypoint upload at 115200 baud, {} ms latency, {:.1} % loss: Stop on the robot's wire {:.1} ms after the call at the median, {:.1} ms at worst (bound: one frame {:.1} ms + 10 ms + latency), robot stopped {:.1} ms after at worst; {} runs. The same upload to its end through the session: {:.3}× its wire time",
                    b.latency_ms,
                    b.loss * 100.0,
                    b.p50_ms,
                    b.max_ms,
                    b.frame_time_ms,
                    b.max_stopped_ms,
                    b.runs,
                    b.session_upload_ratio
                );
            }
        }
        Command::Bench(BenchCmd::Upload(cmd)) => {
            let windows: Vec<u8> = match cmd.window {
                Some(w) => vec![w],
                None => vec![hilare_protocol::link::MAX_WINDOW as u8, 1],
            };
            let mut results = Vec::new();
            for w in windows {
                results.push(bench::upload(
                    cmd.waypoints,
                    cmd.baud,
                    cmd.latency_ms,
                    cmd.loss,
                    w,
                    cmd.runs,
                )?);
            }
            if cmd.json {
                println!("{}", serde_json::to_string_pretty(&results)?);
            } else {
                for b in &results {
                    println!(
                        "upload: {} waypoints, {} baud, {} ms latency, {:.1} % loss, window {:>2}: {:.3} s for {:.3} s of wire time = {:.3}× (worst {:.3}×), {:.1} retransmissions, {} runs",
                        b.waypoints,
                        b.baud,
                        b.latency_ms,
                        b.loss * 100.0,
                        b.window,
                        b.mean_upload_s,
                        b.mean_wire_time_s,
                        b.mean_ratio,
                        b.max_ratio,
                        b.mean_retransmissions,
                        b.runs
                    );
                }
            }
        }
    }
    Ok(())
}

fn tune(cmd: TuneCmd) -> anyhow::Result<()> {
    let (waypoints, base) = simulate::load_plan(&cmd.waypoints, None)?;
    let cfg = hilare_daemon::tools::tune::TuneConfig {
        waypoints,
        start: cmd.start,
        base,
        evaluations: cmd.evaluations,
        archive: cmd.archive.max(1),
        particles: cmd.particles.max(2),
        seed: cmd.seed,
    };
    let r = hilare_daemon::tools::tune::tune(&cfg)?;
    std::fs::create_dir_all(&cmd.out)
        .with_context(|| format!("cannot create {}", cmd.out.display()))?;
    let write = |name: &str, text: String| -> anyhow::Result<()> {
        let p = cmd.out.join(name);
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))
    };
    write("front.json", serde_json::to_string_pretty(&r.front)?)?;
    write(
        "front.csv",
        hilare_daemon::tools::tune::front_csv(&r.front)?,
    )?;
    write("front.svg", hilare_daemon::tools::tune::front_svg(&r))?;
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
        let show = |name: &str, p: &hilare_daemon::tools::tune::Point| {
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

async fn emulate(cmd: EmulateCmd) -> anyhow::Result<()> {
    let pty = Pty::open(Some(&cmd.pty))
        .with_context(|| format!("cannot create the pty at {}", cmd.pty.display()))?;
    println!("{}", pty.path().display());
    eprintln!(
        "emulated e-puck ({:?} firmware) on {} (-> {}): {} baud, {} ms latency, {} loss, {} corruption, seed {}; Ctrl-C stops it",
        cmd.protocol,
        pty.path().display(),
        pty.device.display(),
        cmd.baud,
        cmd.latency_ms,
        cmd.loss,
        cmd.corrupt,
        cmd.seed
    );
    let emulator = Emulator::spawn(
        EmulatorConfig {
            baud: cmd.baud,
            latency_ms: cmd.latency_ms,
            loss: cmd.loss,
            corrupt: cmd.corrupt,
            seed: cmd.seed,
            start: cmd.start,
            time_scale: cmd.time_scale,
            protocol: cmd.protocol,
            byte_loss: cmd.byte_loss,
            stall_every: cmd.stall_every,
            stall_ms: cmd.stall_ms,
            drop_set_speed_at_ms: cmd.drop_set_speed_at_ms,
            ..EmulatorConfig::default()
        },
        pty,
    );
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        r = tokio::signal::ctrl_c() => r?,
        _ = term.recv() => {}
    }
    let stats = emulator.stop()?;
    eprintln!(
        "emulator stopped after {:.1} s of robot time; {} bytes in, {} out; {} + {} frames dropped, {} + {} bytes corrupted",
        stats.simulated_ms as f64 / 1000.0,
        stats.uplink.bytes_sent,
        stats.downlink.bytes_sent,
        stats.uplink.frames_dropped,
        stats.downlink.frames_dropped,
        stats.uplink.bytes_corrupted,
        stats.downlink.bytes_corrupted
    );
    // On stdout, for whoever started the emulator to check what the robot was
    // left doing; nobody may be reading any more, which is fine.
    let p = stats.true_pose;
    let speeds = match stats.final_speeds {
        Some((l, r)) => format!("{l},{r}"),
        None => "-".into(),
    };
    let mut out = std::io::stdout();
    let _ = writeln!(
        out,
        "final wheel speeds {speeds} steps/s, true pose {:.2},{:.2},{:.4}",
        p.x_mm, p.y_mm, p.theta_rad
    );
    let _ = out.flush();
    Ok(())
}

async fn upload(cmd: UploadCmd) -> anyhow::Result<()> {
    let file = PlanFile::read(&cmd.waypoints)?;
    // The robot's own capacity is checked once its hello says what it is.
    let wps = file.waypoints(u16::MAX as usize)?;
    let params = match &file.params {
        Some(p) => Some(p.apply(ControllerParams::PAPER)?),
        None => None,
    };
    let timeout = Duration::from_secs_f64(cmd.timeout_s.max(1.0));
    let mut link = SerialLink::open(
        &cmd.device,
        LinkOptions {
            baud: cmd.baud,
            window: cmd.window,
            ..LinkOptions::default()
        },
    )?;
    let info = link.connect(Duration::from_secs(10)).await?;
    if !cmd.json {
        eprintln!(
            "connected to {} on {} (plan capacity {}, window {})",
            info.firmware_id, cmd.device, info.plan_capacity, info.window
        );
    }
    if let Some(p) = params {
        link.request(HostMsg::SetParams(p), timeout)
            .await
            .context("setting controller parameters")?;
    }
    let bar = if cmd.json || !std::io::stderr().is_terminal() {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(wps.len() as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} waypoints {elapsed_precise}",
        ) {
            b.set_style(style);
        }
        b
    };
    // The plan's CRC is its id, so uploading the same file again is skipped.
    let plan_id = plan_crc32(&wps);
    let report = link
        .upload(&wps, plan_id, cmd.start, timeout, |acked, _| {
            bar.set_position(acked as u64)
        })
        .await;
    bar.finish_and_clear();
    let report = report?;
    if cmd.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} waypoints {} in {:.2} s ({} frames, {} bytes, {} retransmissions; wire time {:.2} s){}",
            report.waypoints,
            if report.outcome == "committed" {
                "committed"
            } else {
                "already on the robot, not sent"
            },
            report.elapsed_s,
            report.frames_sent,
            report.bytes_sent,
            report.retransmissions,
            report.wire_time_s,
            if cmd.start { "; started" } else { "" }
        );
    }
    Ok(())
}
