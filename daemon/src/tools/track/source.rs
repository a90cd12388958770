//! Where frames come from: a V4L2 camera, or image files (a directory of them, in name order)
//! for offline use and tests. Each frame carries its capture time on the wall clock.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::Context;

use super::GrayFrame;

/// A frame and when it was captured.
#[derive(Debug, Clone)]
pub struct TimedFrame {
    /// The frame, grey.
    pub frame: GrayFrame,
    /// Capture time on the wall clock (the daemon's, on the same machine or NTP/PTP).
    pub captured: SystemTime,
    /// Where it came from, for messages.
    pub label: String,
}

/// Reads one image file (PNG, PGM/PPM) as grey.
pub fn read_image(path: &Path) -> anyhow::Result<GrayFrame> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read {}", path.display()))?
        .decode()
        .with_context(|| {
            format!(
                "{} is not an image hilare can read (PNG or PNM)",
                path.display()
            )
        })?
        .into_luma8();
    Ok(GrayFrame {
        width: img.width(),
        height: img.height(),
        pixels: img.into_raw(),
    })
}

/// Writes a grey frame as PNG.
pub fn write_png(frame: &GrayFrame, path: &Path) -> anyhow::Result<()> {
    let img = image::GrayImage::from_raw(frame.width, frame.height, frame.pixels.clone())
        .context("frame size does not match its pixels")?;
    img.save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The image files to read: each path given, or a directory's PNG/PGM/PPM files in name order.
pub fn image_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut in_dir: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        matches!(
                            e.to_ascii_lowercase().as_str(),
                            "png" | "pgm" | "ppm" | "pnm"
                        )
                    })
                })
                .collect();
            in_dir.sort();
            anyhow::ensure!(
                !in_dir.is_empty(),
                "{} has no PNG or PGM frames",
                p.display()
            );
            files.extend(in_dir);
        } else {
            files.push(p.clone());
        }
    }
    anyhow::ensure!(!files.is_empty(), "no frames given");
    Ok(files)
}

/// A V4L2 capture device streaming grey (GREY) or YUYV frames, whose luma is used.
pub struct Camera {
    stream: linuxvideo::stream::ReadStream,
    width: u32,
    height: u32,
    bytes_per_line: u32,
    yuyv: bool,
    latency: Duration,
    label: String,
}

impl std::fmt::Debug for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Camera")
            .field("label", &self.label)
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

const GREY: linuxvideo::format::PixelFormat =
    linuxvideo::format::PixelFormat::from_fourcc(*b"GREY");

impl Camera {
    /// Opens `device` at `width × height`; frames are stamped at the time they are dequeued
    /// less `latency` (the exposure-to-dequeue delay of the camera, measured or estimated).
    pub fn open(device: &Path, width: u32, height: u32, latency: Duration) -> anyhow::Result<Self> {
        use linuxvideo::format::{PixFormat, PixelFormat};
        let mut last_err = None;
        for fourcc in [GREY, PixelFormat::YUYV] {
            let dev = linuxvideo::Device::open(device)
                .with_context(|| format!("cannot open the camera {}", device.display()))?;
            match dev.video_capture(PixFormat::new(width, height, fourcc)) {
                Ok(cap) => {
                    let f = cap.format();
                    let (got, w, h) = (f.pixel_format(), f.width(), f.height());
                    let bytes_per_line = f.bytes_per_line();
                    if got != fourcc || w != width || h != height {
                        last_err = Some(anyhow::anyhow!(
                            "{} offers {w}×{h} {got:?} for {width}×{height} {fourcc:?}",
                            device.display(),
                        ));
                        continue;
                    }
                    let stream = cap
                        .into_stream()
                        .with_context(|| format!("cannot stream from {}", device.display()))?;
                    return Ok(Self {
                        stream,
                        width,
                        height,
                        bytes_per_line,
                        yuyv: fourcc == PixelFormat::YUYV,
                        latency,
                        label: device.display().to_string(),
                    });
                }
                Err(e) => last_err = Some(e.into()),
            }
        }
        Err(last_err
            .unwrap_or_else(|| anyhow::anyhow!("no format"))
            .context(format!(
                "{} captures neither GREY nor YUYV at {width}×{height} (the calibration's size); `v4l2-ctl --list-formats-ext -d {}` lists what it offers",
                device.display(),
                device.display()
            )))
    }

    /// The next frame, waiting for it.
    pub fn next_frame(&mut self) -> anyhow::Result<TimedFrame> {
        let (w, h, bpl, yuyv) = (
            self.width as usize,
            self.height as usize,
            self.bytes_per_line as usize,
            self.yuyv,
        );
        let pixels = self.stream.dequeue(|buf| {
            let step = if yuyv { 2 } else { 1 };
            let row_bytes = w * step;
            if buf.is_error() || bpl < row_bytes || buf.len() < bpl * (h - 1) + row_bytes {
                return Err(std::io::Error::other(format!(
                    "a short or damaged frame ({} bytes)",
                    buf.len()
                )));
            }
            let mut out = Vec::with_capacity(w * h);
            for r in 0..h {
                let row = &buf[r * bpl..r * bpl + row_bytes];
                out.extend(row.iter().step_by(step));
            }
            Ok(out)
        });
        let dequeued = SystemTime::now();
        let pixels = pixels.with_context(|| format!("cannot read a frame from {}", self.label))?;
        Ok(TimedFrame {
            frame: GrayFrame {
                width: self.width,
                height: self.height,
                pixels,
            },
            captured: dequeued.checked_sub(self.latency).unwrap_or(dequeued),
            label: self.label.clone(),
        })
    }
}
