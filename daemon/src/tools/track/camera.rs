//! The camera's calibration: OpenCV's pinhole model with its five distortion coefficients
//! (`cv::calibrateCamera`, ROS `camera_calibration`), read from a TOML file.

use std::path::Path;

use anyhow::Context;
use serde::Deserialize;

/// A calibrated camera: intrinsics and distortion at one resolution.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Image width the calibration was made at, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length along x, px.
    pub fx: f64,
    /// Focal length along y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Radial distortion, r².
    #[serde(default)]
    pub k1: f64,
    /// Radial distortion, r⁴.
    #[serde(default)]
    pub k2: f64,
    /// Tangential distortion.
    #[serde(default)]
    pub p1: f64,
    /// Tangential distortion.
    #[serde(default)]
    pub p2: f64,
    /// Radial distortion, r⁶.
    #[serde(default)]
    pub k3: f64,
}

impl Calibration {
    /// Reads and checks a calibration file.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the camera calibration {}", path.display()))?;
        let c: Calibration = toml::from_str(&text)
            .with_context(|| format!("camera calibration {}", path.display()))?;
        c.check()
            .with_context(|| format!("camera calibration {}", path.display()))?;
        Ok(c)
    }

    /// Refuses values no camera has.
    pub fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.width > 0 && self.height > 0,
            "width and height must be positive"
        );
        for (name, v) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("cx", self.cx),
            ("cy", self.cy),
            ("k1", self.k1),
            ("k2", self.k2),
            ("p1", self.p1),
            ("p2", self.p2),
            ("k3", self.k3),
        ] {
            anyhow::ensure!(v.is_finite(), "{name} = {v} is not a finite number");
        }
        anyhow::ensure!(
            self.fx > 0.0 && self.fy > 0.0,
            "fx and fy are focal lengths in pixels and must be positive"
        );
        Ok(())
    }

    /// Where the ray through normalised image point (x, y) (z = 1) lands in the image, px.
    pub fn project(&self, x: f64, y: f64) -> [f64; 2] {
        let [xd, yd] = self.distort(x, y);
        [self.fx * xd + self.cx, self.fy * yd + self.cy]
    }

    fn distort(&self, x: f64, y: f64) -> [f64; 2] {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        [
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        ]
    }

    /// The normalised image point (x, y) whose ray lands on pixel (u, v): the distortion
    /// inverted by Gauss-Newton on the forward model (exact to 1e-12 where it converges).
    pub fn undistort(&self, u: f64, v: f64) -> [f64; 2] {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let [fx, fy] = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-13 && ey.abs() < 1e-13 {
                break;
            }
            // Numerical Jacobian of the distortion: cheap, and exact enough for a 2×2 step.
            let h = 1e-7;
            let [ax, ay] = self.distort(x + h, y);
            let [bx, by] = self.distort(x, y + h);
            let (j11, j21) = ((ax - fx) / h, (ay - fy) / h);
            let (j12, j22) = ((bx - fx) / h, (by - fy) / h);
            let det = j11 * j22 - j12 * j21;
            if det.abs() < 1e-12 {
                break;
            }
            x -= (j22 * ex - j12 * ey) / det;
            y -= (-j21 * ex + j11 * ey) / det;
        }
        [x, y]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn webcam() -> Calibration {
        Calibration {
            width: 1280,
            height: 720,
            fx: 900.0,
            fy: 905.0,
            cx: 645.0,
            cy: 355.0,
            k1: -0.12,
            k2: 0.05,
            p1: 0.001,
            p2: -0.0005,
            k3: -0.01,
        }
    }

    #[test]
    fn undistortion_inverts_the_distortion_over_the_whole_image() {
        let c = webcam();
        let mut worst: f64 = 0.0;
        for v in (0..=720).step_by(40) {
            for u in (0..=1280).step_by(40) {
                let [x, y] = c.undistort(u as f64, v as f64);
                let [u2, v2] = c.project(x, y);
                worst = worst.max((u2 - u as f64).hypot(v2 - v as f64));
            }
        }
        assert!(worst < 1e-6, "round trip off by {worst} px");
        // And the distortion is not nothing: a corner pixel moves by pixels.
        let [x, y] = c.undistort(0.0, 0.0);
        let ideal = [c.fx * x + c.cx, c.fy * y + c.cy];
        assert!(ideal[0].hypot(ideal[1]) > 20.0, "{ideal:?}");
    }

    #[test]
    fn a_calibration_file_is_read_and_bad_values_refused() {
        let good = "width = 640\nheight = 480\nfx = 600\nfy = 600\ncx = 320\ncy = 240\nk1 = -0.1\n";
        let c: Calibration = toml::from_str(good).expect("parses");
        c.check().expect("valid");
        assert_eq!(c.k2, 0.0);
        let bad: Calibration =
            toml::from_str("width = 640\nheight = 480\nfx = -600\nfy = 600\ncx = 320\ncy = 240\n")
                .expect("parses");
        let e = bad.check().expect_err("negative focal length");
        assert!(e.to_string().contains("fx and fy"), "{e}");
        let e = toml::from_str::<Calibration>(
            "width = 640\nheight = 480\nfx = 600\nfy = 600\ncx = 320\ncy = 240\nk4 = 1\n",
        )
        .expect_err("unknown key");
        assert!(e.to_string().contains("k4"), "{e}");
    }
}
