//! A minimal openpi server for testing clients and process plugins: it answers every
//! observation with its state repeated 50 times (a hold policy), and can be told to be slow,
//! to exit or to hang after some requests.
//!
//! `openpi-echo-server --port P [--delay-ms MS] [--exit-after N] [--hang-after N]`

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use openpi_wire::{PolicyServer, ServeConfig};
use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Observation, Policy, PolicyError, PolicyInfo,
    RotationConvention,
};

struct Echo {
    delay: Duration,
    exit_after: Option<u64>,
    hang_after: Option<u64>,
    served: Arc<AtomicU64>,
}

impl Policy for Echo {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "echo".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            chunk_length: 50,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let served = self.served.fetch_add(1, Ordering::SeqCst);
        if self.exit_after.is_some_and(|n| served >= n) {
            eprintln!("echo server: exiting after {served} requests as asked");
            std::process::exit(3);
        }
        if self.hang_after.is_some_and(|n| served >= n) {
            eprintln!("echo server: hanging after {served} requests as asked");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        std::thread::sleep(self.delay);
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.info().convention,
            actions: vec![observation.state.clone(); 50],
        })
    }
}

fn parse() -> Result<(u16, Echo), String> {
    let mut args = std::env::args().skip(1);
    let mut port = None;
    let mut echo = Echo {
        delay: Duration::ZERO,
        exit_after: None,
        hang_after: None,
        served: Arc::new(AtomicU64::new(0)),
    };
    while let Some(flag) = args.next() {
        let mut value = |name: &str| args.next().ok_or_else(|| format!("{name} needs a value"));
        let number = |s: String| {
            s.parse::<u64>()
                .map_err(|_| format!("{s:?} is not a number"))
        };
        match flag.as_str() {
            "--port" => {
                port = Some(
                    number(value("--port")?)?
                        .try_into()
                        .map_err(|_| "port out of range")?,
                )
            }
            "--delay-ms" => echo.delay = Duration::from_millis(number(value("--delay-ms")?)?),
            "--exit-after" => echo.exit_after = Some(number(value("--exit-after")?)?),
            "--hang-after" => echo.hang_after = Some(number(value("--hang-after")?)?),
            other => return Err(format!("unknown argument {other:?}")),
        }
    }
    Ok((port.ok_or("--port is required")?, echo))
}

fn main() -> ExitCode {
    let (port, echo) = match parse() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("openpi-echo-server: {e}");
            return ExitCode::from(2);
        }
    };
    let server =
        match PolicyServer::bind(("127.0.0.1", port), Box::new(echo), ServeConfig::default()) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("openpi-echo-server: cannot bind port {port}: {e}");
                return ExitCode::from(1);
            }
        };
    println!("echo server listening on 127.0.0.1:{port}");
    match server.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("openpi-echo-server: {e}");
            ExitCode::from(1)
        }
    }
}
