//! Synthetic camera frames for the tracker's tests and benchmark: tag36h11 tags (their bitmaps
//! from the AprilTag library itself) placed at known arena poses, seen through a camera with a
//! known calibration, pose and tilt, supersampled, then blurred and given sensor noise.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{Calibration, GrayFrame, TAG36H11_IDS};

/// A tag36h11 tag's cells, row 0 the printed tag's top: 10 × 10 with its white border.
#[derive(Debug, Clone, PartialEq)]
pub struct TagBitmap {
    /// Cells a side (10 for tag36h11: 8 of the black square and 1 of white border each side).
    pub cells: usize,
    /// Cells of the black square's edge (8).
    pub black_cells: usize,
    /// `cells × cells`, true = white.
    pub white: Vec<bool>,
}

impl TagBitmap {
    /// The bitmap of tag `id`, drawn by the AprilTag library's `apriltag_to_image`.
    #[allow(unsafe_code)]
    pub fn tag36h11(id: u32) -> Option<Self> {
        if id >= TAG36H11_IDS {
            return None;
        }
        // SAFETY: the family is created and destroyed here; `id` is within its codes (checked
        // above, where the C function would assert), and the image is read within its stride
        // and height, then destroyed.
        unsafe {
            let fam = apriltag_sys::tag36h11_create();
            if fam.is_null() {
                return None;
            }
            let black_cells = (*fam).width_at_border as usize;
            let im = apriltag_sys::apriltag_to_image(fam, id as i32);
            let out = if im.is_null() {
                None
            } else {
                let (w, h, stride) = ((*im).width as usize, (*im).height as usize, (*im).stride);
                let buf = std::slice::from_raw_parts((*im).buf, stride as usize * h);
                let white = (0..h)
                    .flat_map(|r| (0..w).map(move |c| (r, c)))
                    .map(|(r, c)| buf[r * stride as usize + c] > 127)
                    .collect();
                apriltag_sys::image_u8_destroy(im);
                (w == h).then_some(TagBitmap {
                    cells: w,
                    black_cells,
                    white,
                })
            };
            apriltag_sys::tag36h11_destroy(fam);
            out
        }
    }
}

/// A tag in the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedTag {
    /// Its cells.
    pub bitmap: TagBitmap,
    /// Centre, arena mm.
    pub x_mm: f64,
    /// Centre, arena mm.
    pub y_mm: f64,
    /// Height of its plane above the floor, mm.
    pub z_mm: f64,
    /// The direction its printed top faces, rad counter-clockwise from x.
    pub theta_rad: f64,
    /// Edge of its black square, mm.
    pub size_mm: f64,
}

/// The camera: calibration and pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SynthCamera {
    /// Intrinsics and distortion.
    pub calibration: Calibration,
    /// Centre, arena mm.
    pub position_mm: [f64; 3],
    /// Rotation of the image about the vertical: 0 has the image's x along the arena's x.
    pub yaw_rad: f64,
    /// Tilt from looking straight down, about the image's x axis.
    pub tilt_rad: f64,
}

impl SynthCamera {
    /// Camera axes (image x, image y, optical axis) in arena coordinates.
    fn axes(&self) -> [[f64; 3]; 3] {
        let (sy, cy) = self.yaw_rad.sin_cos();
        let (st, ct) = self.tilt_rad.sin_cos();
        // Straight down: x = (1,0,0), y = (0,−1,0), z = (0,0,−1); tilt turns y and z about x.
        let x0 = [1.0, 0.0, 0.0];
        let y0 = [0.0, -ct, -st];
        let z0 = [0.0, st, -ct];
        let yaw = |v: [f64; 3]| [cy * v[0] - sy * v[1], sy * v[0] + cy * v[1], v[2]];
        [yaw(x0), yaw(y0), yaw(z0)]
    }

    /// Where an arena point appears in the image, px; `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let [ax, ay, az] = self.axes();
        let d = [
            p[0] - self.position_mm[0],
            p[1] - self.position_mm[1],
            p[2] - self.position_mm[2],
        ];
        let dot = |a: [f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        let z = dot(az);
        (z > 0.0).then(|| self.calibration.project(dot(ax) / z, dot(ay) / z))
    }
}

/// Blur and noise of a rendered frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Degradation {
    /// Gaussian blur, px (0: none).
    pub blur_px: f64,
    /// Standard deviation of the sensor noise, grey levels.
    pub noise: f64,
    /// Seed of the noise.
    pub seed: u64,
}

const BLACK: f64 = 25.0;
const WHITE: f64 = 230.0;
const FLOOR: f64 = 140.0;

/// Renders `tags` as `camera` sees them, `ss × ss` samples a pixel.
pub fn render(camera: &SynthCamera, tags: &[PlacedTag], ss: usize, d: Degradation) -> GrayFrame {
    render_culled(camera, tags, ss, d, true)
}

/// [`render`]; `cull`: sample only the pixels a tag can cover (false: every pixel, to check
/// that culling changes no pixel).
fn render_culled(
    camera: &SynthCamera,
    tags: &[PlacedTag],
    ss: usize,
    d: Degradation,
    cull: bool,
) -> GrayFrame {
    let c = camera.calibration;
    let (w, h) = (c.width as usize, c.height as usize);
    let [ax, ay, az] = camera.axes();
    // The undistorted ray at every pixel corner, worked out when a pixel needs it; samples in
    // between are interpolated (the distortion is smooth over a pixel).
    let gw = w + 1;
    let mut grid: Vec<[f64; 2]> = vec![[f64::NAN; 2]; gw * (h + 1)];
    let mut corner = |u: usize, v: usize| {
        let g = &mut grid[v * gw + u];
        if g[0].is_nan() {
            *g = c.undistort(u as f64 - 0.5, v as f64 - 0.5);
        }
        *g
    };
    // Where in the image each tag can be; a pixel outside them all is floor at every sample,
    // so it is not sampled, and one inside is sampled against the tags that can cover it.
    let boxes: Vec<[f64; 4]> = tags
        .iter()
        .map(|t| if cull { image_box(camera, t) } else { WHOLE })
        .collect();
    // Each tag's heading and cell size, worked out once rather than at every sample.
    let placed: Vec<_> = tags
        .iter()
        .map(|t| {
            let (st, ct) = t.theta_rad.sin_cos();
            let cell = cell_mm(t);
            (t, st, ct, cell, cell * t.bitmap.cells as f64 / 2.0)
        })
        .collect();
    let shade = |n: [f64; 2], near: &[usize]| -> f64 {
        let dir = [
            ax[0] * n[0] + ay[0] * n[1] + az[0],
            ax[1] * n[0] + ay[1] * n[1] + az[1],
            ax[2] * n[0] + ay[2] * n[1] + az[2],
        ];
        let o = camera.position_mm;
        // The highest tag plane hit first: a raised tag hides the floor under it.
        let mut best: Option<(f64, f64)> = None;
        for &(t, st, ct, cell, half) in near.iter().map(|&i| &placed[i]) {
            if dir[2].abs() < 1e-12 {
                continue;
            }
            let s = (t.z_mm - o[2]) / dir[2];
            if s <= 0.0 {
                continue;
            }
            let (px, py) = (o[0] + s * dir[0] - t.x_mm, o[1] + s * dir[1] - t.y_mm);
            // Right of the printed tag: its top direction turned a quarter clockwise.
            let a = px * st - py * ct;
            let b = px * ct + py * st;
            if a.abs() >= half || b.abs() >= half {
                continue;
            }
            let col = ((a + half) / cell) as usize;
            let row = ((half - b) / cell) as usize;
            let n = t.bitmap.cells;
            let white = t.bitmap.white[row.min(n - 1) * n + col.min(n - 1)];
            if best.is_none_or(|(z, _)| t.z_mm > z) {
                best = Some((t.z_mm, if white { WHITE } else { BLACK }));
            }
        }
        best.map_or(FLOOR, |(_, v)| v)
    };
    let mut img = vec![FLOOR; w * h];
    let mut near = Vec::with_capacity(tags.len());
    for v in 0..h {
        for u in 0..w {
            let (x, y) = (u as f64, v as f64);
            near.clear();
            near.extend((0..tags.len()).filter(|&i| {
                let [u0, u1, v0, v1] = boxes[i];
                x + 0.5 >= u0 && x - 0.5 <= u1 && y + 0.5 >= v0 && y - 0.5 <= v1
            }));
            if near.is_empty() {
                continue;
            }
            let (p00, p10) = (corner(u, v), corner(u + 1, v));
            let (p01, p11) = (corner(u, v + 1), corner(u + 1, v + 1));
            let mut acc = 0.0;
            for j in 0..ss {
                let fy = (j as f64 + 0.5) / ss as f64;
                for i in 0..ss {
                    let fx = (i as f64 + 0.5) / ss as f64;
                    let lerp = |k: usize| {
                        (1.0 - fy) * ((1.0 - fx) * p00[k] + fx * p10[k])
                            + fy * ((1.0 - fx) * p01[k] + fx * p11[k])
                    };
                    acc += shade([lerp(0), lerp(1)], &near);
                }
            }
            img[v * w + u] = acc / (ss * ss) as f64;
        }
    }
    if d.blur_px > 0.0 {
        img = gaussian_blur(&img, w, h, d.blur_px);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(d.seed);
    let normal = Normal::new(0.0, d.noise.max(0.0)).ok();
    let pixels = img
        .iter()
        .map(|&v| {
            let n = match &normal {
                Some(n) if d.noise > 0.0 => n.sample(&mut rng),
                _ => 0.0,
            };
            // Dither the quantisation as a sensor's noise does.
            let dither: f64 = rng.random::<f64>() - 0.5;
            (v + n + dither).round().clamp(0.0, 255.0) as u8
        })
        .collect();
    GrayFrame {
        width: w as u32,
        height: h as u32,
        pixels,
    }
}

/// The side of one of tag `t`'s cells: `size_mm` spans its black cells.
fn cell_mm(t: &PlacedTag) -> f64 {
    t.size_mm / t.bitmap.black_cells as f64
}

/// A box holding every pixel.
const WHOLE: [f64; 4] = [
    f64::NEG_INFINITY,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::INFINITY,
];

/// The pixels tag `t` can cover, `[u_min, u_max, v_min, v_max]`: its outline projected, each
/// edge at 17 points (the distortion bends it), widened by 2 px; the whole image if any of it
/// is behind the camera.
fn image_box(camera: &SynthCamera, t: &PlacedTag) -> [f64; 4] {
    let (st, ct) = t.theta_rad.sin_cos();
    let half = cell_mm(t) * t.bitmap.cells as f64 / 2.0;
    let mut b = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    const STEPS: usize = 16;
    for k in 0..=STEPS {
        let s = -half + 2.0 * half * k as f64 / STEPS as f64;
        for (a, bb) in [(-half, s), (half, s), (s, -half), (s, half)] {
            // The inverse of the turn `shade` reads a tag's cells with.
            let (px, py) = (a * st + bb * ct, -a * ct + bb * st);
            let Some([u, v]) = camera.project([t.x_mm + px, t.y_mm + py, t.z_mm]) else {
                return WHOLE;
            };
            if !(u.is_finite() && v.is_finite()) {
                return WHOLE;
            }
            b = [b[0].min(u), b[1].max(u), b[2].min(v), b[3].max(v)];
        }
    }
    [b[0] - 2.0, b[1] + 2.0, b[2] - 2.0, b[3] + 2.0]
}

fn gaussian_blur(img: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / sum).collect();
    let pass = |src: &[f64], horizontal: bool| -> Vec<f64> {
        let mut out = vec![0.0; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut acc = 0.0;
                for (i, kv) in k.iter().enumerate() {
                    let o = i as isize - r;
                    let (sx, sy) = if horizontal {
                        ((x + o).clamp(0, w as isize - 1), y)
                    } else {
                        (x, (y + o).clamp(0, h as isize - 1))
                    };
                    acc += kv * src[sy as usize * w + sx as usize];
                }
                out[y as usize * w + x as usize] = acc;
            }
        }
        out
    };
    pass(&pass(img, true), false)
}

/// A lab's set-up for the tests and the benchmark: a 1200 × 800 mm arena, corner tags 0–3
/// (80 mm) 40 mm inside its corners, robots' tags 50 mm on tops 50 mm high, and a camera
/// with a 60° horizontal view 1.6 m above the floor, tilted 5° and yawed 2°, with a webcam's
/// distortion, at `width × height`.
pub mod lab {
    use super::*;
    use crate::tools::track::{ArenaTags, CornerTag, RobotTag, TrackConfig};

    /// Arena size, mm.
    pub const ARENA_MM: [f64; 2] = [1200.0, 800.0];
    /// Corner tags' edge, mm.
    pub const CORNER_SIZE_MM: f64 = 80.0;
    /// Robot tags' edge, mm.
    pub const ROBOT_SIZE_MM: f64 = 50.0;
    /// Robot tags' height above the floor, mm.
    pub const ROBOT_HEIGHT_MM: f64 = 50.0;

    /// The corner tags' ids and centres.
    pub fn corners() -> Vec<CornerTag> {
        let [w, h] = ARENA_MM;
        [
            (0, 40.0, 40.0),
            (1, w - 40.0, 40.0),
            (2, w - 40.0, h - 40.0),
            (3, 40.0, h - 40.0),
        ]
        .into_iter()
        .map(|(tag, x_mm, y_mm)| CornerTag { tag, x_mm, y_mm })
        .collect()
    }

    /// A tracker config for robots `r1`… with tags 10, 11, …, each sending to `udp[i]` if given.
    pub fn config(robots: usize, udp: &[std::net::SocketAddr]) -> TrackConfig {
        TrackConfig {
            arena: ArenaTags { corners: corners() },
            robots: (0..robots)
                .map(|i| RobotTag {
                    id: format!("r{}", i + 1),
                    tag: 10 + i as u32,
                    height_mm: ROBOT_HEIGHT_MM,
                    size_mm: Some(ROBOT_SIZE_MM),
                    udp: udp.get(i).copied(),
                })
                .collect(),
            decimate: 1.0,
            threads: 1,
        }
    }

    /// The camera at `width × height` (a 16:9 or 4:3 webcam with a 60° horizontal view).
    pub fn camera(width: u32, height: u32) -> SynthCamera {
        let f = width as f64 / 2.0 / (30.0f64.to_radians()).tan();
        SynthCamera {
            calibration: Calibration {
                width,
                height,
                fx: f,
                fy: f * 1.002,
                cx: width as f64 / 2.0 + 3.5,
                cy: height as f64 / 2.0 - 2.5,
                k1: -0.11,
                k2: 0.04,
                p1: 0.0008,
                p2: -0.0004,
                k3: -0.006,
            },
            // Tilted 5° towards +y: 140 mm behind the arena's centre, it looks at the centre.
            position_mm: [ARENA_MM[0] / 2.0 + 15.0, ARENA_MM[1] / 2.0 - 140.0, 1600.0],
            yaw_rad: 2f64.to_radians(),
            tilt_rad: 5f64.to_radians(),
        }
    }

    /// The scene: the corner tags and robots' tags at `poses` (x_mm, y_mm, theta_rad).
    pub fn scene(poses: &[(f64, f64, f64)]) -> Vec<PlacedTag> {
        let corner = |c: &CornerTag| PlacedTag {
            bitmap: TagBitmap::tag36h11(c.tag).unwrap_or_else(|| unreachable!("ids 0-3")),
            x_mm: c.x_mm,
            y_mm: c.y_mm,
            z_mm: 0.0,
            theta_rad: 0.0,
            size_mm: CORNER_SIZE_MM,
        };
        corners()
            .iter()
            .map(corner)
            .chain(poses.iter().enumerate().filter_map(|(i, &(x, y, th))| {
                Some(PlacedTag {
                    bitmap: TagBitmap::tag36h11(10 + i as u32)?,
                    x_mm: x,
                    y_mm: y,
                    z_mm: ROBOT_HEIGHT_MM,
                    theta_rad: th,
                    size_mm: ROBOT_SIZE_MM,
                })
            }))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn culling_changes_no_pixel() {
        // Small, for speed, and wide-angle, for the distortion that bends the tags' edges;
        // tags by the image's edges and corners, where it bends them most, and one raised
        // over a corner tag, hiding part of it.
        let camera = lab::camera(200, 150);
        let mut tags = lab::scene(&[
            (60.0, 60.0, 0.4),
            (600.0, 400.0, -1.2),
            (1150.0, 420.0, 2.9),
        ]);
        tags.push(PlacedTag {
            x_mm: 1130.0,
            y_mm: 770.0,
            ..tags[5].clone()
        });
        let d = Degradation {
            blur_px: 0.0,
            noise: 0.0,
            seed: 1,
        };
        let culled = render_culled(&camera, &tags, 2, d, true);
        let full = render_culled(&camera, &tags, 2, d, false);
        let tagged = full.pixels.iter().filter(|&&p| p != FLOOR as u8).count();
        assert!(tagged > 300, "the tags are in view: {tagged} pixels");
        let differ = culled
            .pixels
            .iter()
            .zip(&full.pixels)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differ, 0, "pixels changed by culling");
    }
}
