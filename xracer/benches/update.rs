//! X-Racer update latency.
fn main() {}
