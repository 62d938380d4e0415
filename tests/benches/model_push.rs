//! Placeholder until the push benchmark lands (issue 9): prints nothing, measures nothing.
fn main() {}
