//! Round-trip latency over loopback: one observation with a 480x640 ultrasound frame and two
//! 224x224 RGB frames, a (50, 6) reply; plus the codec's share of it.

use criterion::{Criterion, criterion_main};
use openpi_wire::codec::{self, Limits};
use openpi_wire::messages::{self, Timing};
use openpi_wire::{ClientConfig, Dtype, OpenpiClient, PolicyServer, ServeConfig};
use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Image, Observation, Policy, PolicyError,
    PolicyInfo, RotationConvention,
};

fn convention() -> ActionConvention {
    ActionConvention {
        space: ActionSpace::AbsoluteTcpPose,
        rotation: RotationConvention::RollPitchYaw,
    }
}

/// Holds the state: the cheapest possible policy, so the bench measures the transport.
struct Hold;

impl Policy for Hold {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "hold".into(),
            version: "bench".into(),
            convention: convention(),
            chunk_length: 50,
            weights_sha256: None,
        }
    }
    fn reset(&mut self) -> Result<(), PolicyError> {
        Ok(())
    }
    fn infer(&mut self, o: &Observation) -> Result<ActionChunk, PolicyError> {
        Ok(ActionChunk {
            observation_tick: o.tick,
            convention: convention(),
            actions: vec![o.state.clone(); 50],
        })
    }
}

fn observation() -> Observation {
    let image = |h: usize, w: usize| {
        Image::new(
            h,
            w,
            3,
            (0..h * w * 3).map(|i| (i * 31 % 251) as u8).collect(),
        )
        .unwrap()
    };
    Observation {
        tick: 0,
        robot_time_s: 0.0,
        prompt: "Acquire the left kidney long-axis view".into(),
        state: vec![0.45, 0.0, 0.25, 3.1, 0.0, 0.0],
        side_camera: Some(image(224, 224)),
        wrist_camera: Some(image(224, 224)),
        ultrasound: Some(image(480, 640)),
        wrench: [0.0; 6],
    }
}

fn bench(c: &mut Criterion) {
    let obs = observation();
    let server = PolicyServer::bind("127.0.0.1:0", Box::new(Hold), ServeConfig::default())
        .unwrap()
        .spawn()
        .unwrap();
    let mut client = OpenpiClient::connect(ClientConfig::new(&server.url()).unwrap()).unwrap();
    c.bench_function("round_trip_loopback_us480x640_rgb2x224_reply50x6", |b| {
        b.iter(|| client.infer(&obs).unwrap());
    });
    c.bench_function("encode_observation", |b| {
        b.iter(|| messages::encode_observation(&obs, &Default::default()).unwrap())
    });
    let request = messages::encode_observation(&obs, &Default::default()).unwrap();
    c.bench_function("decode_observation", |b| {
        b.iter(|| {
            let v = codec::unpack(&request, &Limits::default()).unwrap();
            messages::decode_observation(&v, &Default::default(), 0, 0.0).unwrap()
        })
    });
    let reply =
        messages::encode_reply(&vec![obs.state.clone(); 50], Dtype::F32, &Timing::default())
            .unwrap();
    c.bench_function("decode_reply_50x6_f4", |b| {
        b.iter(|| {
            messages::decode_reply(&codec::unpack(&reply, &Limits::default()).unwrap()).unwrap()
        })
    });
}

/// criterion's generated entry point (its macro emits an undocumented `pub fn`).
#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::bench);
}
criterion_main!(group::benches);
