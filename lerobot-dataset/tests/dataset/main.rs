//! Integration tests of the LeRobot dataset writer and checker (one test
//! binary: each extra binary costs a slow link of parquet).

mod bad_input;
mod common;
mod props;
mod python;
mod rolling;
mod round_trip;
