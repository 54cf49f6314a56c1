//! openpi-compatible policy transport (DESIGN.md section 5).
//!
//! - [`codec`]: msgpack-numpy, byte-compatible with `openpi_client.msgpack_numpy`;
//! - [`messages`]: observation requests, action replies and metadata on [`policy_api`] types;
//! - [`client`]: [`OpenpiClient`], a [`policy_api::Policy`] that talks to any openpi server
//!   (deadline, reconnect with backoff, API key, `openpis://` / `wss://`, `/healthz`);
//! - [`tls`]: the server certificate checks (site CA, pin, Mozilla roots) and TLS configs;
//! - [`server`]: [`PolicyServer`], serving any `Policy` to any openpi client;
//! - [`process`]: [`ProcessPlugin`], a server the supervisor spawns, watches and stops.
//!
//! Everything a server sends is untrusted: this crate decodes defensively (size, depth and
//! node limits, clear one-line errors) but never judges the actions themselves; that is
//! [`policy_api::OutputCheck`]'s job. It must never block forever: every read has a deadline.

pub mod client;
pub mod codec;
pub mod messages;
pub mod process;
pub mod server;
pub mod tls;
pub mod transport;

pub use client::{Backoff, ClientConfig, ClientError, OpenpiClient};
pub use codec::{CodecError, Dtype, Limits, NdArray};
pub use process::{OutputLine, ProcessError, ProcessPlugin};
pub use server::{PolicyServer, ServeConfig, ServerHandle};
pub use tls::TlsOptions;
pub use transport::{Endpoint, OpenError};
