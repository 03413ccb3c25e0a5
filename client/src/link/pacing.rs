//! Server-advised pacing on the client: in async mode the link waits at least the interval the
//! server advises (`PredictResponse.advised_interval_ms`) between requests, but never so long that
//! the plan it runs would end before the next chunk can arrive.
//!
//! A request may go when nothing is in flight and either the advised interval has passed, or the
//! plan is about to run out: its end less the expected round trip (a smoothed round trip plus four
//! times its smoothed deviation, as TCP's retransmission timer estimates it) and a margin of
//! [`DEADLINE_MARGIN_TICKS`] control periods. The interval is counted from the last response's
//! arrival less the smoothed round trip (on average the last send): a robot whose answer came late
//! in a burst asks later next time, so robots that asked together drift apart instead of queueing
//! together at every interval. The link looks only at ticks, so the interval counts as passed from
//! half a period before it (the nearest tick, not the next one: the advised rate on average). With no advice, no plan, sync mode or
//! pacing turned off, every opportunity is taken as before. Pure state with an injected clock; the
//! link asks it once per fresh observation (on the link task, never on the tick).

use std::time::Duration;

/// Control periods of margin kept between the expected arrival of the next chunk and the plan's end
/// (the link only checks at ticks, and a tick may run late).
pub const DEADLINE_MARGIN_TICKS: f64 = 3.0;
/// Weight of a new round trip in the smoothed round trip (TCP's 1/8).
pub const RTT_GAIN: f64 = 0.125;
/// Weight of a new deviation in the smoothed deviation (TCP's 1/4).
pub const RTT_DEVIATION_GAIN: f64 = 0.25;
/// Smoothed deviations added to the smoothed round trip for the expected round trip.
pub const RTT_DEVIATIONS: f64 = 4.0;

/// The pacing state of one link.
#[derive(Debug, Clone, PartialEq)]
pub struct Pacer {
    enabled: bool,
    period_s: f64,
    advised: Duration,
    srtt_s: Option<f64>,
    rttvar_s: f64,
    last_sent: Option<Duration>,
    last_arrival: Option<Duration>,
}

impl Pacer {
    /// A pacer for a loop of period `period_s`; `enabled` false never holds a request back.
    pub fn new(enabled: bool, period_s: f64) -> Self {
        Self {
            enabled,
            period_s,
            advised: Duration::ZERO,
            srtt_s: None,
            rttvar_s: 0.0,
            last_sent: None,
            last_arrival: None,
        }
    }

    /// A response arrived at `now` after `round_trip`, advising `advised_ms` (0: none).
    pub fn on_response(&mut self, now: Duration, advised_ms: u32, round_trip: Duration) {
        self.last_arrival = Some(now);
        self.advised = Duration::from_millis(u64::from(advised_ms));
        let r = round_trip.as_secs_f64();
        match self.srtt_s {
            None => {
                self.srtt_s = Some(r);
                self.rttvar_s = r / 2.0;
            }
            Some(s) => {
                self.rttvar_s += RTT_DEVIATION_GAIN * ((s - r).abs() - self.rttvar_s);
                self.srtt_s = Some(s + RTT_GAIN * (r - s));
            }
        }
    }

    /// A request went at `now`.
    pub fn on_sent(&mut self, now: Duration) {
        self.last_sent = Some(now);
    }

    /// The interval in effect: the server's advice while pacing is on, else zero.
    pub fn interval(&self) -> Duration {
        if self.enabled {
            self.advised
        } else {
            Duration::ZERO
        }
    }

    /// The round trip the next request is expected to take at worst (zero before any response).
    pub fn expected_round_trip(&self) -> Duration {
        let s = self.srtt_s.unwrap_or(0.0) + RTT_DEVIATIONS * self.rttvar_s;
        Duration::try_from_secs_f64(s).unwrap_or(Duration::MAX)
    }

    /// The latest time a request may go for its chunk to arrive before `plan_end`.
    pub fn send_by(&self, plan_end: Duration) -> Duration {
        let margin = Duration::try_from_secs_f64(DEADLINE_MARGIN_TICKS * self.period_s)
            .unwrap_or(Duration::ZERO);
        plan_end
            .saturating_sub(self.expected_round_trip())
            .saturating_sub(margin)
    }

    /// When the advised interval has passed: from the last arrival less the smoothed round trip,
    /// never before the last send (`None`: nothing sent or answered yet).
    pub fn interval_passed_at(&self) -> Option<Duration> {
        let (sent, arrival) = (self.last_sent?, self.last_arrival?);
        let srtt =
            Duration::try_from_secs_f64(self.srtt_s.unwrap_or(0.0)).unwrap_or(Duration::ZERO);
        let from = arrival.saturating_sub(srtt).max(sent.min(arrival));
        Some(from.saturating_add(self.interval()))
    }

    /// Whether a request may go at the tick at `now`, the plan in effect ending at `plan_end`
    /// (`None`: no plan, so nothing to run on while waiting).
    pub fn may_send(&self, now: Duration, plan_end: Option<Duration>) -> bool {
        if self.interval().is_zero() {
            return true;
        }
        let (Some(passed_at), Some(end)) = (self.interval_passed_at(), plan_end) else {
            return true;
        };
        let half_period =
            Duration::try_from_secs_f64(self.period_s / 2.0).unwrap_or(Duration::ZERO);
        now.saturating_add(half_period) >= passed_at || now >= self.send_by(end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD_S: f64 = 1.0 / 30.0;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn without_advice_every_opportunity_is_taken() {
        let mut p = Pacer::new(true, PERIOD_S);
        p.on_sent(ms(0));
        assert!(p.may_send(ms(1), Some(ms(1000))));
        p.on_response(ms(20), 0, ms(20));
        assert!(p.may_send(ms(21), Some(ms(1000))));
    }

    #[test]
    fn the_advised_interval_holds_requests_back_until_its_nearest_tick() {
        let mut p = Pacer::new(true, PERIOD_S);
        p.on_sent(ms(0));
        p.on_response(ms(20), 200, ms(20));
        // Expected round trip 20 + 4 * 10 = 60 ms; margin 100 ms: a plan ending at 1 s is safe
        // until 840 ms.
        assert_eq!(p.expected_round_trip(), ms(60));
        assert_eq!(p.send_by(ms(1000)), ms(840));
        // From the arrival (20) less the smoothed round trip (20): 200 ms after the send.
        assert_eq!(p.interval_passed_at(), Some(ms(200)));
        assert!(!p.may_send(ms(21), Some(ms(1000))));
        // Half a period (16.7 ms) early counts: the tick nearest 200 ms.
        assert!(!p.may_send(ms(183), Some(ms(1000))));
        assert!(p.may_send(ms(184), Some(ms(1000))));
    }

    #[test]
    fn a_late_answer_pushes_the_next_request_later() {
        let mut p = Pacer::new(true, PERIOD_S);
        p.on_sent(ms(0));
        p.on_response(ms(20), 200, ms(20));
        // Sent at 200, answered late in a burst at 300 (100 ms): smoothed 30 ms, so the interval
        // counts from 270, not from the send at 200.
        p.on_sent(ms(200));
        p.on_response(ms(300), 200, ms(100));
        assert_eq!(p.interval_passed_at(), Some(ms(470)));
    }

    #[test]
    fn the_plan_deadline_wins_over_any_advice() {
        let mut p = Pacer::new(true, PERIOD_S);
        p.on_sent(ms(0));
        p.on_response(ms(20), u32::MAX, ms(20));
        assert!(!p.may_send(ms(500), Some(ms(1000))));
        assert!(!p.may_send(ms(839), Some(ms(1000))));
        assert!(p.may_send(ms(840), Some(ms(1000))));
        // No plan to run on: never wait.
        assert!(p.may_send(ms(21), None));
    }

    #[test]
    fn turned_off_it_ignores_the_advice() {
        let mut p = Pacer::new(false, PERIOD_S);
        p.on_sent(ms(0));
        p.on_response(ms(20), 300, ms(20));
        assert_eq!(p.interval(), Duration::ZERO);
        assert!(p.may_send(ms(21), Some(ms(1000))));
    }

    #[test]
    fn the_round_trip_estimate_follows_tcp_smoothing() {
        let mut p = Pacer::new(true, PERIOD_S);
        p.on_response(ms(100), 0, ms(100));
        // srtt 100, rttvar 50.
        assert_eq!(p.expected_round_trip(), ms(300));
        p.on_response(ms(300), 0, ms(200));
        // rttvar 50 + 0.25 * (100 - 50) = 62.5; srtt 100 + 0.125 * 100 = 112.5: 112.5 + 250 = 362.5.
        assert_eq!(p.expected_round_trip(), Duration::from_micros(362_500));
    }
}
