//! CRC-32 (ISO-HDLC, as in zlib and Ethernet) for frames and whole plans.

use crate::messages::Waypoint;

/// The one CRC-32 algorithm used on the wire.
pub(crate) static CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// CRC-32 of a byte slice.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// Incremental CRC-32 over the waypoints of a plan, fed in order.
///
/// Each waypoint contributes `x_mm` then `y_mm` as little-endian IEEE-754
/// `f32`, so both ends agree on the value whatever the chunking was.
pub struct PlanCrc {
    digest: crc::Digest<'static, u32>,
}

impl PlanCrc {
    /// An empty digest.
    pub const fn new() -> Self {
        Self {
            digest: CRC32.digest(),
        }
    }

    /// Adds one waypoint.
    pub fn update(&mut self, wp: &Waypoint) {
        self.digest.update(&wp.x_mm.to_le_bytes());
        self.digest.update(&wp.y_mm.to_le_bytes());
    }

    /// The CRC of everything added so far.
    pub fn finish(self) -> u32 {
        self.digest.finalize()
    }
}

impl Default for PlanCrc {
    fn default() -> Self {
        Self::new()
    }
}

/// CRC-32 of a whole plan, as carried by `PlanCommit`.
pub fn plan_crc32<'a>(waypoints: impl IntoIterator<Item = &'a Waypoint>) -> u32 {
    let mut crc = PlanCrc::new();
    for wp in waypoints {
        crc.update(wp);
    }
    crc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_value_of_the_algorithm() {
        // The standard check value of CRC-32/ISO-HDLC.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn plan_crc_depends_on_order_and_values() {
        let a = Waypoint::new(1.0, 2.0);
        let b = Waypoint::new(3.0, 4.0);
        assert_ne!(plan_crc32(&[a, b]), plan_crc32(&[b, a]));
        assert_ne!(plan_crc32(&[a]), plan_crc32(&[Waypoint::new(1.0, 2.5)]));
        assert_eq!(plan_crc32(&[a, b]), plan_crc32(&[a, b]));
    }
}
