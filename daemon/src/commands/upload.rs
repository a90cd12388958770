//! `hilare upload`.

use std::time::Duration;

use anyhow::Context;
use hilare_protocol::{plan_crc32, ControllerParams, HostMsg};

use crate::cli::UploadCmd;
use crate::robot::link::{LinkOptions, SerialLink};
use crate::tools::plan_file::PlanFile;

pub(super) async fn run(cmd: UploadCmd) -> anyhow::Result<()> {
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
    let bar = super::progress_bar(
        cmd.json,
        wps.len() as u64,
        "{bar:40} {pos}/{len} waypoints {elapsed_precise}",
    );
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
