//! rr-xracer: run the X-Racer reference stack over a recording.
fn main() {}
