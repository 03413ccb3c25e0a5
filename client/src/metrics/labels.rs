//! The label values of the client's labelled families that are known before the run: every one of
//! them is exported from the first scrape, at zero, so that a rate or an absent-series alert works
//! before the first event.

use crate::link::GRPC_CODES;

/// `reason` values of `abp_client_held_ticks_total`: why the tick held its command instead of
/// following a plan (the report's `starved_ticks`, `startup_hold_ticks`, `sync_wait_ticks`).
pub const HELD_REASONS: [&str; 3] = ["starved", "first_plan", "sync_wait"];

/// `reason` values of `abp_client_responses_dropped_total`: why a response never became a plan
/// (the report's `stale_responses`, `error_responses`, `invalid_responses`).
pub const DROP_REASONS: [&str; 3] = ["stale", "refused", "invalid"];

/// `code` label of gRPC status `code`, snake case as the server's `abp_errors_total`
/// (`InvalidArgument` -> `invalid_argument`); `None` for OK and for numbers that are no code.
pub fn code_label(code: usize) -> Option<&'static str> {
    Some(match code {
        1 => "cancelled",
        2 => "unknown",
        3 => "invalid_argument",
        4 => "deadline_exceeded",
        5 => "not_found",
        6 => "already_exists",
        7 => "permission_denied",
        8 => "resource_exhausted",
        9 => "failed_precondition",
        10 => "aborted",
        11 => "out_of_range",
        12 => "unimplemented",
        13 => "internal",
        14 => "unavailable",
        15 => "data_loss",
        16 => "unauthenticated",
        _ => return None,
    })
}

/// Every non-OK gRPC code with its label: the `code` values of `abp_client_refused_responses_total`
/// (an in-band refusal with a number that is no code counts as `unknown`, as the link does).
pub fn refusal_codes() -> impl Iterator<Item = (usize, &'static str)> {
    (1..GRPC_CODES).filter_map(|c| code_label(c).map(|l| (c, l)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::safety::SafetyKind;

    #[test]
    fn codes_are_the_sixteen_non_ok_grpc_codes_named_as_the_server_names_them() {
        let codes: Vec<(usize, &str)> = refusal_codes().collect();
        assert_eq!(codes.len(), 16);
        for (code, label) in codes {
            // tonic's own name of the code, in snake case (the server's `code_label`).
            let name = format!("{:?}", tonic::Code::from_i32(code as i32));
            let snake: String = name
                .chars()
                .enumerate()
                .flat_map(|(i, c)| {
                    let sep = (i > 0 && c.is_ascii_uppercase()).then_some('_');
                    sep.into_iter()
                        .chain(std::iter::once(c.to_ascii_lowercase()))
                })
                .collect();
            assert_eq!(label, snake);
        }
        assert_eq!(code_label(0), None);
        assert_eq!(code_label(GRPC_CODES), None);
    }

    #[test]
    fn reasons_and_kinds_are_distinct_snake_case_names() {
        let kinds: Vec<&str> = SafetyKind::ALL.iter().map(|k| k.as_str()).collect();
        for set in [&HELD_REASONS[..], &DROP_REASONS[..], &kinds[..]] {
            for (i, a) in set.iter().enumerate() {
                assert!(a.chars().all(|c| c.is_ascii_lowercase() || c == '_'), "{a}");
                assert!(!set[..i].contains(a), "{a} twice");
            }
        }
    }
}
