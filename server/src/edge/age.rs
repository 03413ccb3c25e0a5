//! Maximum connection age, so that a fleet rebalances: long-lived `StreamPredict` streams move to a
//! restarted or added replica instead of staying where they first landed.
//!
//! A connection accepted at `t0` gets a deadline `t0 + max_age * j`, with `j` drawn uniformly from
//! `[1 - AGE_JITTER, 1 + AGE_JITTER]` per stream (a robot holds one stream per connection), so a
//! fleet that connected at once does not reconnect in lockstep (gRPC's `MAX_CONNECTION_AGE` jitters
//! the same +/-10 %). A long-lived stream on a connection that was sent GOAWAY keeps running, so the
//! stream itself carries the signal: every response at or past the deadline has `stream_ending`
//! set, and at `deadline + grace` the server stops reading the stream's requests, answers those
//! already read (flagged) and ends it cleanly (status OK); with a grace of 0 it also ends right
//! after the first flagged response. The client opens its next stream when it reads the flag and
//! closes this one itself (see the client's `link::stream`); a server that reports its load in
//! `GetPolicySpec` ends a stream with OK for its age only, so a client that had nothing in flight
//! at the cut, and so saw no flag, reads the clean end as the same request to move.
//!
//! The connection's GOAWAY is tonic's own `max_connection_age`, which cannot jitter per connection:
//! it is sent at [`ConnectionAge::goaway_after`], the earliest deadline, so no new stream opens on an
//! aged connection, while the streams already open keep their own jittered deadline.

use std::time::{Duration, Instant};

use abp_proto::v1;
use futures::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::Status;

/// Relative jitter of each connection's age: +/-10 %, as gRPC's `MAX_CONNECTION_AGE`.
pub const AGE_JITTER: f64 = 0.1;

/// The configured age and grace (`max_connection_age_s`, `max_connection_age_grace_s`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionAge {
    /// Mean age at which a connection's streams are told to move.
    pub max_age: Duration,
    /// How long a stream that was told goes on being served before the server ends it.
    pub grace: Duration,
}

/// When one stream is told to move and when it is ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamDeadline {
    /// Responses from this instant on carry `stream_ending`.
    pub move_at: Instant,
    /// The stream ends here at the latest (`move_at + grace`).
    pub end_at: Instant,
    /// The grace is 0: end right after the first response that carried the flag.
    pub end_after_flag: bool,
}

impl ConnectionAge {
    /// The age after which tonic sends GOAWAY on every connection: the earliest jittered deadline.
    pub fn goaway_after(&self) -> Duration {
        self.max_age.mul_f64(1.0 - AGE_JITTER)
    }

    /// The deadline of a stream on a connection accepted at `accepted`; `unit` in `[0, 1]` picks the
    /// jitter (a draw of `rand::random` in the service, fixed values in tests).
    pub fn deadline(&self, accepted: Instant, unit: f64) -> StreamDeadline {
        let factor = 1.0 - AGE_JITTER + 2.0 * AGE_JITTER * unit.clamp(0.0, 1.0);
        let move_at = accepted + self.max_age.mul_f64(factor);
        StreamDeadline {
            move_at,
            end_at: move_at + self.grace,
            end_after_flag: self.grace.is_zero(),
        }
    }
}

/// `answers` with the deadline applied: responses at or past `move_at` are flagged
/// `stream_ending`; at `end_at` `cut` is cancelled, which must stop the reading of requests that
/// `answers` answers (the service's `take_until`), so the stream ends once the answers already in the
/// model are out; it ends after the first flagged response when the grace is 0.
pub fn age_limited<S>(
    answers: S,
    deadline: StreamDeadline,
    cut: CancellationToken,
) -> impl Stream<Item = Result<v1::PredictResponse, Status>> + Send + 'static
where
    S: Stream<Item = Result<v1::PredictResponse, Status>> + Send + 'static,
{
    let end = tokio::time::sleep_until(tokio::time::Instant::from_std(deadline.end_at));
    let state = (Box::pin(answers), Box::pin(end), false);
    futures::stream::unfold(state, move |(mut answers, mut end, done)| {
        let cut = cut.clone();
        async move {
            if done {
                return None;
            }
            let item = loop {
                tokio::select! {
                    biased;
                    item = answers.next() => break item?,
                    () = &mut end, if !cut.is_cancelled() => cut.cancel(),
                }
            };
            let mut finished = false;
            let item = item.map(|mut response| {
                if Instant::now() >= deadline.move_at {
                    response.stream_ending = true;
                    finished = deadline.end_after_flag;
                }
                response
            });
            Some((item, (answers, end, finished)))
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn age(max_age_ms: u64, grace_ms: u64) -> ConnectionAge {
        ConnectionAge {
            max_age: Duration::from_millis(max_age_ms),
            grace: Duration::from_millis(grace_ms),
        }
    }

    #[test]
    fn the_deadline_spans_plus_minus_ten_percent_of_the_age() {
        let t0 = Instant::now();
        let a = age(10_000, 3_000);
        assert_eq!(
            a.deadline(t0, 0.0).move_at,
            t0 + Duration::from_millis(9_000)
        );
        assert_eq!(
            a.deadline(t0, 0.5).move_at,
            t0 + Duration::from_millis(10_000)
        );
        assert_eq!(
            a.deadline(t0, 1.0).move_at,
            t0 + Duration::from_millis(11_000)
        );
        // Out-of-range draws are clamped, never beyond the band.
        assert_eq!(
            a.deadline(t0, 7.0).move_at,
            t0 + Duration::from_millis(11_000)
        );
        assert_eq!(
            a.deadline(t0, -1.0).move_at,
            t0 + Duration::from_millis(9_000)
        );
        let d = a.deadline(t0, 1.0);
        assert_eq!(d.end_at, t0 + Duration::from_millis(14_000));
        assert!(!d.end_after_flag);
        assert!(age(10_000, 0).deadline(t0, 0.3).end_after_flag);
        assert_eq!(a.goaway_after(), Duration::from_millis(9_000));
    }

    fn response(id: u64) -> Result<v1::PredictResponse, Status> {
        Ok(v1::PredictResponse {
            request_id: id,
            ..Default::default()
        })
    }

    #[tokio::test]
    async fn responses_past_the_deadline_are_flagged_and_grace_zero_ends_after_the_first() {
        let now = Instant::now();
        // Already past the deadline: the first response is flagged and is the last.
        let past = StreamDeadline {
            move_at: now,
            end_at: now,
            end_after_flag: true,
        };
        let out: Vec<_> = age_limited(
            futures::stream::iter((1..=3).map(response)),
            past,
            CancellationToken::new(),
        )
        .collect()
        .await;
        assert_eq!(out.len(), 1);
        let first = out[0].as_ref().unwrap();
        assert_eq!((first.request_id, first.stream_ending), (1, true));

        // Far from the deadline: everything passes unflagged.
        let later = StreamDeadline {
            move_at: now + Duration::from_secs(3600),
            end_at: now + Duration::from_secs(3600),
            end_after_flag: false,
        };
        let out: Vec<_> = age_limited(
            futures::stream::iter((1..=3).map(response)),
            later,
            CancellationToken::new(),
        )
        .collect()
        .await;
        let ids: Vec<_> = out
            .iter()
            .map(|r| {
                let r = r.as_ref().unwrap();
                (r.request_id, r.stream_ending)
            })
            .collect();
        assert_eq!(ids, vec![(1, false), (2, false), (3, false)]);
    }

    #[tokio::test(start_paused = true)]
    async fn the_grace_cuts_the_requests_and_the_answers_already_read_still_come() {
        let now = Instant::now();
        let d = StreamDeadline {
            move_at: now,
            end_at: now + Duration::from_millis(250),
            end_after_flag: false,
        };
        // A request read every 100 ms until the cut, each answered 60 ms after it was read: the
        // one read at 200 ms is still answered (at 260 ms) after the cut at 250 ms.
        let cut = CancellationToken::new();
        let requests = futures::stream::unfold(0u64, |n| async move {
            tokio::time::sleep(Duration::from_millis(100)).await;
            Some((n + 1, n + 1))
        })
        .take_until(cut.clone().cancelled_owned());
        // Read eagerly, answered concurrently, as the service's `buffered` does.
        let answers = requests
            .map(|id| async move {
                tokio::time::sleep(Duration::from_millis(60)).await;
                response(id)
            })
            .buffered(4);
        let start = tokio::time::Instant::now();
        let out: Vec<_> = age_limited(answers, d, cut.clone()).collect().await;
        let ids: Vec<_> = out
            .iter()
            .map(|r| {
                let r = r.as_ref().unwrap();
                (r.request_id, r.stream_ending)
            })
            .collect();
        // Read at 100 and 200 ms; the next would come at 360 ms, past the cut.
        assert_eq!(ids, vec![(1, true), (2, true)]);
        assert!(cut.is_cancelled());
        assert_eq!(start.elapsed(), Duration::from_millis(260));
    }
}
