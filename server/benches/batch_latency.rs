//! Placeholder, replaced by the batch latency benchmark.
fn main() {}
