//! Placeholder replaced by the filter benchmarks.
fn main() {}
