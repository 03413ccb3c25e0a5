//! What the recorder thread and the policy link hand to the telemetry logger, and the sender they
//! hand it through: a bounded channel written with `try_send` only, so a producer never waits on the
//! logger (a full queue drops the event and counts it).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::Duration;

use abp_proto::domain::ImageEncoding;
use nalgebra::DMatrix;

use crate::control::record::TickRecord;
use crate::merge::{ExecutedWindow, MergeOutcome};
use crate::trajectory::Trajectory;

/// A new chunk placed as the next plan: the control points as predicted and as merged (after CCR),
/// where it sits on the session clock, and what CCR refitted it against.
#[derive(Debug, Clone)]
pub struct ChunkEvent {
    /// Request id of the response (the plan's trajectory id).
    pub id: u64,
    /// When the response arrived, session clock.
    pub arrival: Duration,
    /// Round trip of the request.
    pub round_trip: Duration,
    /// The first tick allowed to run the plan (the planned switch tick).
    pub start_tick: u64,
    /// Chunk position u_sw of that tick.
    pub switch_u: f64,
    /// The control points as the server sent them, N x D.
    pub predicted: DMatrix<f64>,
    /// The trajectory the plan runs: the spline after merging (CCR), and `t_ref`, P and the step.
    pub trajectory: Arc<Trajectory>,
    /// What the merge did.
    pub outcome: MergeOutcome,
    /// The commanded samples CCR refitted against (`u` in `[0, u_sw)`).
    pub executed: ExecutedWindow,
}

/// A camera frame sent to the policy with an observation.
#[derive(Debug, Clone)]
pub struct FrameEvent {
    /// The observation's tick.
    pub tick: u64,
    /// When the frame was captured, session clock.
    pub capture_time: Duration,
    /// The model's camera name.
    pub camera: String,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// How `data` is encoded.
    pub encoding: ImageEncoding,
    /// The bytes as sent.
    pub data: Vec<u8>,
}

/// How much a [`Note`] matters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoteLevel {
    /// Routine (a reconnect).
    Info,
    /// Something went wrong and the run goes on (a stale, refused or invalid response).
    Warn,
}

/// A link event worth a line in the recording's event log.
#[derive(Debug, Clone)]
pub struct Note {
    /// When, session clock.
    pub time: Duration,
    /// How much it matters.
    pub level: NoteLevel,
    /// What happened.
    pub text: String,
}

/// One item on the queue to the logger.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // ticks, the common case, stay inline: forwarded without allocating
pub enum Event {
    /// A control tick, as the recorder received it.
    Tick(TickRecord),
    /// A new plan.
    Chunk(Box<ChunkEvent>),
    /// A frame sent to the policy.
    Frame(Box<FrameEvent>),
    /// A link event.
    Note(Box<Note>),
    /// Every producer is done: drain, flush and end.
    Finish,
}

/// The producers' end of the queue to the logger; clones share the queue and the drop counter.
#[derive(Debug, Clone)]
pub struct TelemetryTx {
    tx: SyncSender<Event>,
    dropped: Arc<AtomicU64>,
}

impl TelemetryTx {
    /// A sender over `tx`.
    pub fn new(tx: SyncSender<Event>) -> Self {
        Self {
            tx,
            dropped: Arc::new(AtomicU64::new(0)),
        }
    }

    /// The counter of events dropped on a full queue.
    pub fn dropped_counter(&self) -> Arc<AtomicU64> {
        Arc::clone(&self.dropped)
    }

    /// Events dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Hands `event` over without waiting; a full queue (or an ended logger) drops it and counts it.
    pub fn send(&self, event: Event) {
        match self.tx.try_send(event) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// A tick record (`Copy`: nothing is allocated).
    pub fn tick(&self, record: &TickRecord) {
        self.send(Event::Tick(*record));
    }

    /// A line for the event log.
    pub fn note(&self, time: Duration, level: NoteLevel, text: String) {
        self.send(Event::Note(Box::new(Note { time, level, text })));
    }

    /// Tells the logger every producer is done. This one send waits for room: it comes after the
    /// recorder and the link have stopped, and the logger is draining.
    pub(crate) fn finish(&self) {
        let _ = self.tx.send(Event::Finish);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_queue_drops_and_counts_without_waiting() {
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let sender = TelemetryTx::new(tx);
        let record = TickRecord::empty(7);
        for _ in 0..5 {
            sender.tick(&record);
        }
        assert_eq!(sender.dropped(), 3);
        assert_eq!(rx.try_iter().count(), 2);
        drop(rx);
        sender.tick(&record);
        assert_eq!(sender.clone().dropped(), 4, "clones share the counter");
    }
}
