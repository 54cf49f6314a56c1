//! RTDE (Real-Time Data Exchange, TCP 30004): the wire format and a client.

pub mod protocol;

pub use protocol::{FieldType, RtdeError, Value};
