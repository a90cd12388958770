//! A millisecond clock reading that wraps, and the only operations that are
//! meaningful on one.
//!
//! A `u32` of milliseconds wraps after 49.7 days. Comparing two readings
//! with `<` or mixing one into a wider integer breaks at the wrap, so
//! [`Millis`] has no `Ord` and no arithmetic but wrapping: readings are
//! compared through their signed difference, which is right as long as the
//! two lie within 24.8 days of each other (every deadline in the link is
//! seconds away).

/// A reading of a free-running millisecond clock that wraps after 2³² ms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Millis(u32);

impl Millis {
    /// The clock's zero (boot on the robot).
    pub const ZERO: Self = Self(0);

    /// A reading of `ms` milliseconds on the wrapping clock.
    pub const fn from_ms(ms: u32) -> Self {
        Self(ms)
    }

    /// The raw count, e.g. for the wire's `time_ms`; it wraps.
    pub const fn as_ms(self) -> u32 {
        self.0
    }

    /// The reading `ms` milliseconds later.
    #[must_use]
    pub(crate) const fn add_ms(self, ms: u32) -> Self {
        Self(self.0.wrapping_add(ms))
    }

    /// Milliseconds from `earlier` to `self`, taken modulo 2³² (so a reading
    /// before `earlier` gives a huge number; see [`Millis::saturating_since`]).
    pub const fn since(self, earlier: Self) -> u32 {
        self.0.wrapping_sub(earlier.0)
    }

    /// Milliseconds from `earlier` to `self`, or 0 if `self` is before it.
    pub const fn saturating_since(self, earlier: Self) -> u32 {
        if self.is_before(earlier) {
            0
        } else {
            self.since(earlier)
        }
    }

    /// Whether `self` comes strictly before `other`.
    pub const fn is_before(self, other: Self) -> bool {
        (self.0.wrapping_sub(other.0) as i32) < 0
    }

    /// Whether `self` is `deadline` or later: the deadline is due.
    pub const fn reached(self, deadline: Self) -> bool {
        !self.is_before(deadline)
    }

    /// The earlier of two readings.
    #[must_use]
    pub const fn earliest(self, other: Self) -> Self {
        if other.is_before(self) {
            other
        } else {
            self
        }
    }
}

impl core::ops::Add<u32> for Millis {
    type Output = Self;

    /// The reading `ms` milliseconds later, wrapping.
    fn add(self, ms: u32) -> Self {
        self.add_ms(ms)
    }
}

impl core::ops::AddAssign<u32> for Millis {
    fn add_assign(&mut self, ms: u32) {
        *self = self.add_ms(ms);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_and_distance_hold_across_the_wrap() {
        let before = Millis::from_ms(u32::MAX - 10);
        let after = before + 20;
        assert_eq!(after.as_ms(), 9);
        assert!(before.is_before(after) && !after.is_before(before));
        assert_eq!(after.since(before), 20);
        assert_eq!(before.saturating_since(after), 0);
        assert!(after.reached(before) && after.reached(after) && !before.reached(after));
        assert_eq!(after.earliest(before), before);
        assert_eq!(before.earliest(after), before);
    }
}
