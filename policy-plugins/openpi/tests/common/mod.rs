//! Helpers shared by the loopback and TLS tests: a test policy that counts its calls, a server
//! for it, an observation and a client configuration.

#![allow(dead_code)] // each test binary uses a part

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use openpi_wire::{ClientConfig, PolicyServer, ServeConfig, ServerHandle};
use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Image, Observation, Policy, PolicyError,
    PolicyInfo, RotationConvention,
};

/// Absolute roll-pitch-yaw poses.
pub fn convention() -> ActionConvention {
    ActionConvention {
        space: ActionSpace::AbsoluteTcpPose,
        rotation: RotationConvention::RollPitchYaw,
    }
}

/// What a test sets and reads on a served [`TestPolicy`].
#[derive(Default)]
pub struct Knobs {
    /// Delay before each answer, ms.
    pub delay_ms: AtomicU64,
    /// Calls of `reset` and `infer` so far.
    pub calls: AtomicU64,
}

/// Holds the state, after an adjustable delay, or fails when asked to.
pub struct TestPolicy {
    pub name: &'static str,
    pub knobs: Arc<Knobs>,
    pub fail: bool,
}

impl Policy for TestPolicy {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: self.name.into(),
            version: "t".into(),
            convention: convention(),
            chunk_length: 50,
            weights_sha256: None,
        }
    }
    fn reset(&mut self) -> Result<(), PolicyError> {
        self.knobs.calls.fetch_add(1, Ordering::SeqCst);
        Ok(())
    }
    fn infer(&mut self, o: &Observation) -> Result<ActionChunk, PolicyError> {
        self.knobs.calls.fetch_add(1, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(
            self.knobs.delay_ms.load(Ordering::SeqCst),
        ));
        if self.fail {
            return Err(PolicyError::Failed("the test policy always fails".into()));
        }
        Ok(ActionChunk {
            observation_tick: o.tick,
            convention: convention(),
            actions: vec![o.state.clone(); 50],
        })
    }
}

/// Serves a [`TestPolicy`] on a free loopback port.
pub fn serve(name: &'static str, fail: bool, config: ServeConfig) -> (ServerHandle, Arc<Knobs>) {
    let knobs = Arc::new(Knobs::default());
    let policy = TestPolicy {
        name,
        knobs: Arc::clone(&knobs),
        fail,
    };
    let server = PolicyServer::bind("127.0.0.1:0", Box::new(policy), config).unwrap();
    (server.spawn().unwrap(), knobs)
}

/// Two 224x224 RGB frames and a 480x640 ultrasound frame.
pub fn observation() -> Observation {
    let rgb = |h: usize, w: usize| {
        Image::new(h, w, 3, (0..h * w * 3).map(|i| (i % 251) as u8).collect()).unwrap()
    };
    Observation {
        tick: 17,
        robot_time_s: 1.1,
        prompt: "Acquire the left kidney long-axis view".into(),
        state: vec![0.45, -0.05, 0.25, 3.0, 0.1, -1.5],
        side_camera: Some(rgb(224, 224)),
        wrist_camera: Some(rgb(224, 224)),
        ultrasound: Some(rgb(480, 640)),
        wrench: [0.0; 6],
    }
}

/// The default client configuration with a 2 s connect timeout.
pub fn client(url: &str) -> ClientConfig {
    let mut c = ClientConfig::new(url).unwrap();
    c.connect_timeout = Duration::from_secs(2);
    c
}
