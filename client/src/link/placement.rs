//! How a chunk becomes the plan: placed on the client clock at the tick it can first run, dropped if
//! stale, merged against what the tick executed, and handed to the tick lock-free.

use crate::control::ExecutionMode;
use crate::merge::ExecutedWindow;
use crate::merge::MergeOutcome;
use crate::merge::Placement;
use crate::telemetry::ChunkEvent;
use crate::telemetry::Event;
use crate::telemetry::NoteLevel;
use crate::trajectory::Plan;
use crate::trajectory::chunk_u;
use crate::trajectory::is_stale;
use nalgebra::DMatrix;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use super::{InFlight, Link, PLACE_ATTEMPTS, TICK_IDLE_WAIT};

impl Link {
    /// [`Link::place_at`] for a response arriving now (the unit tests' way in).
    #[cfg(test)]
    pub(super) fn place(&mut self, predicted: DMatrix<f64>, sent: InFlight) -> bool {
        let now = self.ctx.clock.now();
        self.place_at(predicted, sent, now)
    }

    /// Picks the switch tick, checks staleness, merges and publishes a response that arrived at
    /// `arrival`; `false` if no plan was published.
    pub(super) fn place_at(
        &mut self,
        predicted: DMatrix<f64>,
        sent: InFlight,
        arrival: Duration,
    ) -> bool {
        let shared = Arc::clone(&self.ctx.shared);
        let counters = &shared.counters;
        let p = self.spec.history_steps as f64;
        let step_s = self.spec.step_s();
        let period = Duration::from_secs_f64(self.config.period_s);
        let domain_end = self.spec.chunk_len() as f64 - 1.0;
        for attempt in 1..=PLACE_ATTEMPTS {
            self.wait_tick_idle();
            self.ctx
                .history
                .snapshot(self.ctx.history.capacity(), &mut self.snapshot);
            let Some(last) = self.snapshot.meta.last().copied() else {
                return false; // no tick ran yet: nothing to place against
            };
            let start_tick = last.tick + 1;
            let t_sw = last.time + period;
            let t_ref = match self.config.mode {
                ExecutionMode::Async => sent.t_obs,
                // The arm waited: the chunk's first future step is the switch tick.
                ExecutionMode::Sync => t_sw,
            };
            let u_sw = chunk_u(p, t_ref, step_s, t_sw);
            if is_stale(u_sw, domain_end) {
                counters.stale_responses.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(
                    "response {} stale: u_sw = {u_sw:.2} > {domain_end}",
                    sent.id
                );
                self.note(NoteLevel::Warn, || {
                    format!(
                        "response {} stale: u_sw = {u_sw:.2} > {domain_end}, dropped",
                        sent.id
                    )
                });
                return false;
            }
            let mut window = self.executed_window(t_ref, u_sw, period);
            if matches!(self.config.mode, ExecutionMode::Sync) && window.u.is_empty() {
                window = self.held_at_switch(u_sw);
            }
            let placement = Placement {
                id: sent.id,
                t_ref,
                history_steps: p,
                step_s,
                start_tick,
                switch_u: u_sw,
                request_seq: sent.sync_request,
            };
            // A blend over the running plan (fusion) starts from what the tick runs: if the newest
            // plan was superseded before its start tick came, the tick never ran it and still runs
            // the plan it was built on.
            let base = match &self.current {
                Some(cur) if self.merger.reads_running_plan() && cur.start_tick > last.tick => {
                    self.current_base.clone()
                }
                cur => cur.clone(),
            };
            let built = self
                .merger
                .build(predicted.clone(), placement, &window, base.as_ref());
            let (plan, outcome) = match built {
                Ok(b) => b,
                Err(e) => {
                    counters.invalid_responses.fetch_add(1, Ordering::Relaxed);
                    tracing::error!("response {}: {e}", sent.id);
                    return false;
                }
            };
            let raced = self
                .ctx
                .history
                .last_started()
                .is_some_and(|s| s >= start_tick);
            if raced && attempt < PLACE_ATTEMPTS {
                continue;
            }
            if raced {
                counters.late_plans.fetch_add(1, Ordering::Relaxed);
            }
            match outcome {
                MergeOutcome::CcrFailed => {
                    counters.ccr_fallbacks.fetch_add(1, Ordering::Relaxed);
                }
                MergeOutcome::Refitted {
                    max_abs_residual, ..
                } => {
                    let prev =
                        f64::from_bits(counters.ccr_max_residual_bits.load(Ordering::Relaxed));
                    if max_abs_residual > prev {
                        counters
                            .ccr_max_residual_bits
                            .store(max_abs_residual.to_bits(), Ordering::Relaxed);
                    }
                }
                MergeOutcome::Predicted => {}
            }
            if let Some(t) = &self.telemetry {
                t.send(Event::Chunk(Box::new(ChunkEvent {
                    id: sent.id,
                    arrival,
                    round_trip: arrival.saturating_sub(sent.t_sent),
                    start_tick,
                    switch_u: u_sw,
                    predicted,
                    trajectory: Arc::clone(&plan.trajectory),
                    outcome,
                    executed: window,
                })));
            }
            self.publish(plan, base);
            counters.inferences.fetch_add(1, Ordering::Relaxed);
            return true;
        }
        false
    }

    /// The CCR window `[0, u_sw)` from the snapshot. Before the first tick the arm held its start pose,
    /// so when the snapshot reaches back to the first tick, earlier ticks are filled in with the first
    /// command at the loop period (as the observation repeats the first state).
    pub(super) fn executed_window(
        &self,
        t_ref: Duration,
        u_sw: f64,
        period: Duration,
    ) -> ExecutedWindow {
        let p = self.spec.history_steps as f64;
        let step_s = self.spec.step_s();
        let dim = self.ctx.history.dim();
        let snap = &self.snapshot;
        let mut rows: Vec<(f64, usize)> = Vec::with_capacity(snap.len() + self.spec.chunk_len());
        if snap.reaches_start
            && let Some(first) = snap.meta.first()
        {
            // In seconds: padded ticks may lie before the clock's epoch.
            let first_u = chunk_u(p, t_ref, step_s, first.time);
            let ticks_per_step = period.as_secs_f64() / step_s;
            for back in 1u32.. {
                let u = first_u - f64::from(back) * ticks_per_step;
                if u < 0.0 {
                    break;
                }
                if u < u_sw {
                    rows.push((u, 0));
                }
            }
            rows.reverse();
        }
        for (i, meta) in snap.meta.iter().enumerate() {
            let u = chunk_u(p, t_ref, step_s, meta.time);
            if u >= 0.0 && u < u_sw {
                rows.push((u, i));
            }
        }
        let values = DMatrix::from_fn(rows.len(), dim, |r, c| snap.row(rows[r].1, dim)[c]);
        ExecutedWindow {
            u: rows.iter().map(|r| r.0).collect(),
            values,
        }
    }

    /// The CCR window of a sync chunk whose `[0, u_sw)` holds no tick (P = 0: a chunk that starts
    /// at its observation, as LeRobot's do): the arm waited for it, so at the switch it stands where
    /// the last tick left it, and that sample pins the chunk's start there. Without it CCR would have
    /// nothing to solve and every such chunk would switch in with the policy's jump.
    fn held_at_switch(&self, u_sw: f64) -> ExecutedWindow {
        let dim = self.ctx.history.dim();
        let snap = &self.snapshot;
        let last = snap.len().saturating_sub(1);
        ExecutedWindow {
            u: vec![u_sw],
            values: DMatrix::from_row_slice(1, dim, snap.row(last, dim)),
        }
    }

    /// Waits (briefly, spinning) until the tick that began last has written its sample.
    fn wait_tick_idle(&self) {
        let start = std::time::Instant::now();
        while !self.ctx.history.is_idle() && start.elapsed() < TICK_IDLE_WAIT {
            std::thread::yield_now();
        }
    }

    /// Swaps the plan in and retires the old one; a retired plan is freed here once nobody else holds
    /// it, so the control thread never frees one.
    fn publish(&mut self, plan: Plan, base: Option<Arc<Plan>>) {
        let plan = Arc::new(plan);
        // Only a blend over the running plan reads it; holding it otherwise would keep a retired
        // plan alive.
        self.current_base = base.filter(|_| self.merger.reads_running_plan());
        self.ctx.plans.store(Some(Arc::clone(&plan)));
        if let Some(old) = self.current.replace(plan) {
            self.retired.push(old);
        }
        // Freeing a plan can release the last holder of an older one: sweep until nothing changes.
        loop {
            let before = self.retired.len();
            self.retired.retain(|p| Arc::strong_count(p) > 1);
            if self.retired.len() == before {
                break;
            }
        }
    }
}
