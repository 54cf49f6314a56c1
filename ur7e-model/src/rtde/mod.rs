//! RTDE (Real-Time Data Exchange, TCP 30004): the wire format and a client.

pub mod client;
pub mod protocol;

pub use client::{ClientOptions, ControllerVersion, Incoming, Recipe, RtdeClient};
pub use protocol::{FieldType, RtdeError, Value};
