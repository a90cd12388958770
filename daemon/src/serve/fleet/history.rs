//! The SSE stream's replay history: what a reconnecting client missed.

use super::view::StreamEvent;

/// A stream event with its place in the robot's stream, the SSE `id`.
#[derive(Clone, Debug)]
pub struct Published {
    /// Counts from 1 per robot, one per event.
    pub id: u64,
    /// The event.
    pub event: StreamEvent,
}

/// Events other than telemetry kept for clients that reconnect.
pub const REPLAY_EVENTS: usize = 256;

/// The stream's recent history, and the next id.
pub(super) struct History {
    pub(super) next_id: u64,
    pub(super) recent: std::collections::VecDeque<Published>,
}
