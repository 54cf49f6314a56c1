//! `usvla`: the one command-line entry point (DESIGN.md section 9).
fn main() {}
