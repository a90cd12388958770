//! An atomic plan upload over a [`HostLink`]: begin, chunks, commit.
//!
//! The plan goes into the robot's spare buffer and becomes its plan only
//! when the commit's CRC matches, so an upload that fails half-way leaves
//! the robot with the plan it had. A plan the robot already holds (same
//! count and CRC) is not sent again.

use heapless::Deque;

use super::host::{DownReason, HostLink, LinkEvent, SendError};
use super::MAX_WINDOW;
use crate::{plan_crc32, ErrorCode, HostMsg, PlanInfo, Waypoint, MAX_CHUNK_WAYPOINTS};

/// How an upload ended well.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UploadOutcome {
    /// The plan was sent and committed.
    Committed(PlanInfo),
    /// The robot already held this plan; nothing was sent.
    AlreadyHeld(PlanInfo),
}

/// Why an upload failed; the robot keeps the plan it had.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UploadError {
    /// The plan has no waypoints.
    Empty,
    /// More waypoints than the robot holds; nothing was sent.
    TooLarge {
        /// Waypoints in the plan.
        count: usize,
        /// What the robot can hold.
        capacity: u16,
    },
    /// The robot refused a step of the upload.
    Refused(ErrorCode),
    /// The link went down before the commit was acknowledged.
    LinkLost(DownReason),
}

impl core::fmt::Display for UploadError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Empty => f.write_str("the plan has no waypoints"),
            Self::TooLarge { count, capacity } => write!(
                f,
                "the plan has {count} waypoints but the robot holds at most {capacity}; nothing was sent"
            ),
            Self::Refused(e) => write!(f, "the robot refused the plan: {e}; it keeps its previous plan"),
            Self::LinkLost(r) => write!(f, "upload interrupted: {r}; the robot keeps its previous plan"),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// Waiting for the link to be up.
    Waiting,
    /// Sending begin, chunks and commit as the window allows.
    Sending,
    /// Everything sent; waiting for the commit's result.
    Committing,
    /// Only a `Start` for a plan already held.
    Starting,
    /// Finished.
    Finished,
}

/// One plan upload in progress, over waypoints it borrows or owns.
pub struct Uploader<W: AsRef<[Waypoint]>> {
    waypoints: W,
    info: PlanInfo,
    start: bool,
    phase: Phase,
    /// Next item to queue: 0 = begin, 1..=chunks = chunks, chunks + 1 = commit.
    next_item: usize,
    chunks: usize,
    first_seq: Option<u16>,
    last_seq: Option<u16>,
    commit_seq: Option<u16>,
    start_seq: Option<u16>,
    in_flight: Deque<(u16, u16), MAX_WINDOW>,
    waypoints_acked: usize,
    result: Option<Result<UploadOutcome, UploadError>>,
}

impl<W: AsRef<[Waypoint]>> Uploader<W> {
    /// Prepares an upload of `waypoints` as plan `plan_id`; `start` runs it once committed.
    pub fn new(waypoints: W, plan_id: u32, start: bool) -> Self {
        let all = waypoints.as_ref();
        let count = all.len().min(u16::MAX as usize) as u16;
        let chunks = all.len().div_ceil(MAX_CHUNK_WAYPOINTS);
        let crc32 = plan_crc32(all);
        let empty = all.is_empty();
        let mut up = Self {
            waypoints,
            info: PlanInfo {
                plan_id,
                count,
                crc32,
            },
            start,
            phase: Phase::Waiting,
            next_item: 0,
            chunks,
            first_seq: None,
            last_seq: None,
            commit_seq: None,
            start_seq: None,
            in_flight: Deque::new(),
            waypoints_acked: 0,
            result: None,
        };
        if empty {
            up.finish(Err(UploadError::Empty));
        }
        up
    }

    /// Waypoints the robot has acknowledged so far.
    pub fn waypoints_acked(&self) -> usize {
        self.waypoints_acked
    }

    /// Waypoints in the plan.
    pub fn waypoints_total(&self) -> usize {
        self.waypoints.as_ref().len()
    }

    /// Whether the commit has been handed to the link, so the plan may still
    /// become the robot's even if the upload is abandoned now.
    pub fn commit_queued(&self) -> bool {
        self.commit_seq.is_some() || self.start_seq.is_some()
    }

    /// The result, once finished.
    pub fn result(&self) -> Option<Result<UploadOutcome, UploadError>> {
        self.result
    }

    fn finish(&mut self, r: Result<UploadOutcome, UploadError>) {
        if self.result.is_none() {
            self.result = Some(r);
        }
        self.phase = Phase::Finished;
    }

    /// Queues what the window allows. Call after every batch of link events.
    pub fn poll(&mut self, link: &mut HostLink) {
        self.poll_at_most(link, usize::MAX);
    }

    /// Queues at most `limit` more requests, so a caller can keep the link's
    /// queue short and let an urgent request (a stop) go out next.
    pub fn poll_at_most(&mut self, link: &mut HostLink, limit: usize) {
        let mut queued = 0usize;
        if self.phase == Phase::Waiting {
            let Some(robot) = link.robot().filter(|_| link.is_up()) else {
                return;
            };
            if self.waypoints.as_ref().len() > robot.plan_capacity as usize {
                let capacity = robot.plan_capacity;
                self.finish(Err(UploadError::TooLarge {
                    count: self.waypoints.as_ref().len(),
                    capacity,
                }));
                return;
            }
            if robot.plan == Some(self.info) {
                self.waypoints_acked = self.waypoints.as_ref().len();
                if self.start {
                    self.phase = Phase::Starting;
                } else {
                    self.finish(Ok(UploadOutcome::AlreadyHeld(self.info)));
                    return;
                }
            } else {
                self.phase = Phase::Sending;
            }
        }
        if self.phase == Phase::Starting && self.start_seq.is_none() {
            match link.send(HostMsg::Start) {
                Ok(seq) => {
                    self.start_seq = Some(seq);
                    self.first_seq = Some(seq);
                    self.last_seq = Some(seq);
                }
                Err(SendError::WindowFull) => {}
                Err(_) => self.finish(Err(UploadError::LinkLost(DownReason::Silent))),
            }
            return;
        }
        while self.phase == Phase::Sending && link.can_send() && queued < limit {
            let item = self.next_item;
            let msg = if item == 0 {
                HostMsg::PlanBegin {
                    plan_id: self.info.plan_id,
                    count: self.info.count,
                }
            } else if item <= self.chunks {
                let first = (item - 1) * MAX_CHUNK_WAYPOINTS;
                let end = (first + MAX_CHUNK_WAYPOINTS).min(self.waypoints.as_ref().len());
                let Ok(waypoints) = heapless::Vec::from_slice(&self.waypoints.as_ref()[first..end])
                else {
                    return;
                };
                HostMsg::PlanChunk {
                    plan_id: self.info.plan_id,
                    first_index: first as u16,
                    waypoints,
                }
            } else {
                HostMsg::PlanCommit {
                    plan_id: self.info.plan_id,
                    count: self.info.count,
                    crc32: self.info.crc32,
                    start: self.start,
                }
            };
            let Ok(seq) = link.send(msg) else {
                return;
            };
            queued += 1;
            self.last_seq = Some(seq);
            if item == 0 {
                self.first_seq = Some(seq);
            } else if item <= self.chunks {
                let n = ((item - 1) * MAX_CHUNK_WAYPOINTS..self.waypoints.as_ref().len())
                    .take(MAX_CHUNK_WAYPOINTS)
                    .count();
                let _ = self.in_flight.push_back((seq, n as u16));
            } else {
                self.commit_seq = Some(seq);
                self.phase = Phase::Committing;
            }
            self.next_item += 1;
        }
        while let Some(&(seq, n)) = self.in_flight.front() {
            if !link.is_acked(seq) {
                break;
            }
            self.in_flight.pop_front();
            self.waypoints_acked += n as usize;
        }
    }

    fn ours(&self, seq: u16) -> bool {
        match (self.first_seq, self.last_seq) {
            (Some(first), Some(last)) => seq.wrapping_sub(first) <= last.wrapping_sub(first),
            _ => false,
        }
    }

    /// Takes note of one link event.
    pub fn on_event(&mut self, ev: &LinkEvent, link: &mut HostLink) {
        if self.phase == Phase::Finished {
            return;
        }
        match *ev {
            LinkEvent::Down(reason) if self.phase != Phase::Waiting => {
                self.finish(Err(UploadError::LinkLost(reason)));
            }
            LinkEvent::Refused { seq, error } if self.ours(seq) => {
                self.finish(Err(UploadError::Refused(error)));
            }
            LinkEvent::Done { seq } if Some(seq) == self.commit_seq => {
                self.waypoints_acked = self.waypoints.as_ref().len();
                link.note_plan(Some(self.info));
                self.finish(Ok(UploadOutcome::Committed(self.info)));
            }
            LinkEvent::Done { seq } if Some(seq) == self.start_seq => {
                self.finish(Ok(UploadOutcome::AlreadyHeld(self.info)));
            }
            _ => {}
        }
    }
}
