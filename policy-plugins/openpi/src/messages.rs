//! The openpi messages: observation requests, action replies and server metadata, mapped onto
//! [`policy_api`] types with the plugin's [`ObservationKeys`].

use policy_api::{
    ActionConvention, ActionSpace, Image, Observation, ObservationKeys, PolicyInfo,
    RotationConvention,
};
use rmpv::Value;

use crate::codec::{self, CodecError, Dtype, NdArray, get, kind, numbers};

/// Reply key holding the action chunk.
pub const ACTIONS_KEY: &str = "actions";

/// Encodes an observation as an openpi request map: state as a `<f8` vector, images as
/// `(H, W, C)` `|u1` arrays, the prompt as text; absent cameras are left out.
pub fn observation_value(observation: &Observation, keys: &ObservationKeys) -> Value {
    let mut entries = Vec::with_capacity(6);
    let array = |shape: Vec<usize>, values: &[f64]| {
        NdArray::from_f64(shape, values)
            .map(|a| a.to_value())
            .unwrap_or(Value::Nil)
    };
    entries.push((
        Value::from(keys.state.as_str()),
        array(vec![observation.state.len()], &observation.state),
    ));
    for (key, image) in [
        (&keys.side_camera, &observation.side_camera),
        (&keys.wrist_camera, &observation.wrist_camera),
        (&keys.ultrasound_camera, &observation.ultrasound),
    ] {
        if let Some(image) = image {
            let a = NdArray {
                dtype: Dtype::U8,
                shape: vec![image.height, image.width, image.channels],
                data: image.data.clone(),
            };
            entries.push((Value::from(key.as_str()), a.to_value()));
        }
    }
    entries.push((
        Value::from(keys.prompt.as_str()),
        Value::from(observation.prompt.as_str()),
    ));
    if let Some(key) = &keys.wrench {
        entries.push((
            Value::from(key.as_str()),
            array(vec![6], &observation.wrench),
        ));
    }
    Value::Map(entries)
}

/// Encodes an observation request as bytes, byte-identical to packing
/// [`observation_value`] but written straight from the image buffers (one copy).
pub fn encode_observation(
    observation: &Observation,
    keys: &ObservationKeys,
) -> Result<Vec<u8>, CodecError> {
    let too_big = |what: &str| CodecError::Field {
        key: what.to_string(),
        message: "too large for msgpack (4 GiB)".into(),
    };
    let len32 = |n: usize, what: &str| u32::try_from(n).map_err(|_| too_big(what));
    let images: Vec<(&String, &Image)> = [
        (&keys.side_camera, &observation.side_camera),
        (&keys.wrist_camera, &observation.wrist_camera),
        (&keys.ultrasound_camera, &observation.ultrasound),
    ]
    .into_iter()
    .filter_map(|(k, i)| i.as_ref().map(|i| (k, i)))
    .collect();
    let size: usize = images.iter().map(|(_, i)| i.data.len() + 96).sum::<usize>()
        + observation.prompt.len()
        + 256;
    let mut out = Vec::with_capacity(size);
    let entries = 2 + images.len() + usize::from(keys.wrench.is_some());
    // Writes into a Vec cannot fail; only lengths can be out of range.
    let w = &mut out;
    let _ = rmp::encode::write_map_len(w, entries as u32);
    let write_array = |w: &mut Vec<u8>,
                       key: &str,
                       dtype: Dtype,
                       shape: &[usize],
                       data: &[u8]|
     -> Result<(), CodecError> {
        let _ = rmp::encode::write_str(w, key);
        let _ = rmp::encode::write_map_len(w, 4);
        let _ = rmp::encode::write_bin(w, crate::codec::NDARRAY_KEY);
        let _ = rmp::encode::write_bool(w, true);
        let _ = rmp::encode::write_bin(w, b"data");
        let _ = rmp::encode::write_bin_len(w, len32(data.len(), key)?);
        w.extend_from_slice(data);
        let _ = rmp::encode::write_bin(w, b"dtype");
        let _ = rmp::encode::write_str(w, dtype.numpy_str());
        let _ = rmp::encode::write_bin(w, b"shape");
        let _ = rmp::encode::write_array_len(w, len32(shape.len(), key)?);
        for &n in shape {
            let _ = rmp::encode::write_uint(w, n as u64);
        }
        Ok(())
    };
    let f64_bytes = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    write_array(
        w,
        &keys.state,
        Dtype::F64,
        &[observation.state.len()],
        &f64_bytes(&observation.state),
    )?;
    for (key, image) in images {
        write_array(
            w,
            key,
            Dtype::U8,
            &[image.height, image.width, image.channels],
            &image.data,
        )?;
    }
    let _ = rmp::encode::write_str(w, &keys.prompt);
    let _ = rmp::encode::write_str_len(w, len32(observation.prompt.len(), "prompt")?);
    w.extend_from_slice(observation.prompt.as_bytes());
    if let Some(key) = &keys.wrench {
        write_array(w, key, Dtype::F64, &[6], &f64_bytes(&observation.wrench))?;
    }
    Ok(out)
}

fn image(value: &Value, key: &str) -> Result<Image, CodecError> {
    let err = |message: String| CodecError::Array {
        key: key.to_string(),
        message,
    };
    let array = NdArray::from_value(value)
        .map_err(err)?
        .ok_or_else(|| CodecError::Field {
            key: key.into(),
            message: format!("expected an image array, got {}", kind(value)),
        })?;
    if array.dtype != Dtype::U8 {
        return Err(err(format!(
            "image dtype must be |u1, got {}",
            array.dtype.numpy_str()
        )));
    }
    let (h, w, c) = match array.shape[..] {
        [h, w] => (h, w, 1),
        [h, w, c] if (1..=4).contains(&c) => (h, w, c),
        // Channels-first (3, H, W) as some LeRobot pipelines send it: transpose to HWC.
        [c, h, w] if (1..=4).contains(&c) => {
            let mut data = vec![0u8; array.data.len()];
            for ch in 0..c {
                for p in 0..h * w {
                    data[p * c + ch] = array.data[ch * h * w + p];
                }
            }
            return Image::new(h, w, c, data).map_err(|e| err(e.to_string()));
        }
        _ => {
            return Err(err(format!(
                "image shape must be (H, W, C) with C <= 4, got {:?}",
                array.shape
            )));
        }
    };
    Image::new(h, w, c, array.data).map_err(|e| err(e.to_string()))
}

/// Decodes an openpi request map into an [`Observation`] stamped with `tick` and
/// `robot_time_s`; the state is required, cameras and prompt are optional, unknown keys are
/// ignored (openpi clients often send more than a policy reads).
pub fn decode_observation(
    value: &Value,
    keys: &ObservationKeys,
    tick: u64,
    robot_time_s: f64,
) -> Result<Observation, CodecError> {
    if !matches!(value, Value::Map(_)) {
        return Err(CodecError::Field {
            key: "observation".into(),
            message: format!("expected a map, got {}", kind(value)),
        });
    }
    let state_value =
        get(value, &keys.state).ok_or_else(|| CodecError::Missing(keys.state.clone()))?;
    let (shape, state) = numbers(state_value, &keys.state)?;
    if shape.len() > 1 {
        return Err(CodecError::Array {
            key: keys.state.clone(),
            message: format!("state must be a vector, got shape {shape:?}"),
        });
    }
    let camera = |key: &str| {
        get(value, key)
            .filter(|v| !v.is_nil())
            .map(|v| image(v, key))
            .transpose()
    };
    let prompt = match get(value, &keys.prompt) {
        None | Some(Value::Nil) => String::new(),
        Some(Value::String(s)) => s
            .as_str()
            .ok_or_else(|| CodecError::Field {
                key: keys.prompt.clone(),
                message: "prompt is not valid UTF-8".into(),
            })?
            .to_string(),
        Some(other) => {
            return Err(CodecError::Field {
                key: keys.prompt.clone(),
                message: format!("expected a text string, got {}", kind(other)),
            });
        }
    };
    let mut wrench = [0.0; 6];
    if let Some(key) = &keys.wrench
        && let Some(v) = get(value, key)
    {
        let (_, w) = numbers(v, key)?;
        if w.len() != 6 {
            return Err(CodecError::Array {
                key: key.clone(),
                message: format!("wrench needs 6 values, got {}", w.len()),
            });
        }
        wrench.copy_from_slice(&w);
    }
    Ok(Observation {
        tick,
        robot_time_s,
        prompt,
        state,
        side_camera: camera(&keys.side_camera)?,
        wrist_camera: camera(&keys.wrist_camera)?,
        ultrasound: camera(&keys.ultrasound_camera)?,
        wrench,
    })
}

/// Timings a server reports with each reply, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timing {
    /// Time the policy itself took (`policy_timing.infer_ms`).
    pub policy_infer_ms: Option<f64>,
    /// Time the server spent in inference (`server_timing.infer_ms`).
    pub server_infer_ms: Option<f64>,
    /// The previous request's total time on the server (`server_timing.prev_total_ms`).
    pub prev_total_ms: Option<f64>,
}

/// A decoded reply.
#[derive(Clone, Debug, PartialEq)]
pub struct Reply {
    /// The action rows as the server sent them.
    pub actions: Vec<Vec<f64>>,
    /// Their element type on the wire (`<f4` or `<f8`).
    pub dtype: Dtype,
    /// Reported timings.
    pub timing: Timing,
}

/// Encodes a reply: `actions` as a `(T, D)` array of `dtype` plus the timing maps.
pub fn encode_reply(
    actions: &[Vec<f64>],
    dtype: Dtype,
    timing: &Timing,
) -> Result<Vec<u8>, String> {
    let rows = actions.len();
    let width = actions.first().map_or(0, Vec::len);
    if actions.iter().any(|r| r.len() != width) {
        return Err("action rows differ in length".into());
    }
    let flat = actions.concat();
    let array = match dtype {
        Dtype::F32 => NdArray::from_f32(vec![rows, width], &flat)?,
        Dtype::F64 => NdArray::from_f64(vec![rows, width], &flat)?,
        other => return Err(format!("actions cannot be sent as {}", other.numpy_str())),
    };
    let ms = |key: &str, v: Option<f64>| v.map(|v| (Value::from(key), Value::F64(v)));
    let policy_timing: Vec<_> = ms("infer_ms", timing.policy_infer_ms).into_iter().collect();
    let server_timing: Vec<_> = [
        ms("infer_ms", timing.server_infer_ms),
        ms("prev_total_ms", timing.prev_total_ms),
    ]
    .into_iter()
    .flatten()
    .collect();
    Ok(codec::pack(&Value::Map(vec![
        (Value::from(ACTIONS_KEY), array.to_value()),
        (Value::from("policy_timing"), Value::Map(policy_timing)),
        (Value::from("server_timing"), Value::Map(server_timing)),
    ])))
}

/// Decodes a reply map: `actions` must be a 2-D `<f4` or `<f8` array (a 1-D one is one row).
pub fn decode_reply(value: &Value) -> Result<Reply, CodecError> {
    let actions = get(value, ACTIONS_KEY).ok_or_else(|| CodecError::Missing(ACTIONS_KEY.into()))?;
    let err = |message: String| CodecError::Array {
        key: ACTIONS_KEY.into(),
        message,
    };
    let array = NdArray::from_value(actions)
        .map_err(err)?
        .ok_or_else(|| CodecError::Field {
            key: ACTIONS_KEY.into(),
            message: format!("expected an array, got {}", kind(actions)),
        })?;
    if !array.dtype.is_float() {
        return Err(err(format!(
            "actions must be <f4 or <f8, got {}",
            array.dtype.numpy_str()
        )));
    }
    let (rows, width) = match array.shape[..] {
        [t, d] => (t, d),
        [d] => (1, d),
        _ => {
            return Err(err(format!(
                "actions must be (T, D), got shape {:?}",
                array.shape
            )));
        }
    };
    let values = array.to_f64();
    let actions = if width == 0 {
        vec![Vec::new(); rows]
    } else {
        values.chunks(width).map(<[f64]>::to_vec).collect()
    };
    let ms = |map: &str, key: &str| {
        get(value, map)
            .and_then(|m| get(m, key))
            .and_then(|v| numbers(v, key).ok())
            .and_then(|(_, v)| v.first().copied())
    };
    Ok(Reply {
        actions,
        dtype: array.dtype,
        timing: Timing {
            policy_infer_ms: ms("policy_timing", "infer_ms"),
            server_infer_ms: ms("server_timing", "infer_ms"),
            prev_total_ms: ms("server_timing", "prev_total_ms"),
        },
    })
}

/// The metadata map a server sends on connect, describing the policy it serves.
pub fn metadata_value(info: &PolicyInfo, keys: &ObservationKeys) -> Value {
    let text = |s: &str| Value::from(s);
    let space = match info.convention.space {
        ActionSpace::AbsoluteTcpPose => "absolute_tcp_pose",
        ActionSpace::DeltaTcpPose => "delta_tcp_pose",
    };
    let rotation = match info.convention.rotation {
        RotationConvention::RollPitchYaw => "roll_pitch_yaw",
        RotationConvention::RotationVector => "rotation_vector",
        RotationConvention::Quaternion => "quaternion",
    };
    let key_map = keys
        .named()
        .into_iter()
        .map(|(field, key)| (text(field), text(key)))
        .collect();
    Value::Map(vec![
        (text("name"), text(&info.name)),
        (text("version"), text(&info.version)),
        (text("action_space"), text(space)),
        (text("rotation"), text(rotation)),
        (
            text("action_dim"),
            Value::from(info.convention.row_width() as u64),
        ),
        (text("chunk_length"), Value::from(info.chunk_length as u64)),
        (
            text("weights_sha256"),
            info.weights_sha256.as_deref().map_or(Value::Nil, text),
        ),
        (text("observation_keys"), Value::Map(key_map)),
    ])
}

/// What a client can learn from a server's metadata; every field is optional because openpi
/// servers send whatever their policy config holds (often an empty map).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ServerMetadata {
    /// Policy name.
    pub name: Option<String>,
    /// Policy version.
    pub version: Option<String>,
    /// Declared action convention.
    pub convention: Option<ActionConvention>,
    /// Declared chunk length.
    pub chunk_length: Option<usize>,
    /// Declared weights hash.
    pub weights_sha256: Option<String>,
}

/// Reads the fields this project's servers write; absent or odd fields become `None`.
pub fn parse_metadata(value: &Value) -> ServerMetadata {
    let text = |key: &str| get(value, key).and_then(Value::as_str).map(str::to_string);
    let space = match text("action_space").as_deref() {
        Some("absolute_tcp_pose") => Some(ActionSpace::AbsoluteTcpPose),
        Some("delta_tcp_pose") => Some(ActionSpace::DeltaTcpPose),
        _ => None,
    };
    let rotation = match text("rotation").as_deref() {
        Some("roll_pitch_yaw") => Some(RotationConvention::RollPitchYaw),
        Some("rotation_vector") => Some(RotationConvention::RotationVector),
        Some("quaternion") => Some(RotationConvention::Quaternion),
        _ => None,
    };
    ServerMetadata {
        name: text("name"),
        version: text("version"),
        convention: space
            .zip(rotation)
            .map(|(space, rotation)| ActionConvention { space, rotation }),
        chunk_length: get(value, "chunk_length")
            .and_then(Value::as_u64)
            .and_then(|n| usize::try_from(n).ok()),
        weights_sha256: text("weights_sha256"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{Limits, pack, unpack};
    use proptest::prelude::*;

    fn observation() -> Observation {
        Observation {
            tick: 4,
            robot_time_s: 0.25,
            prompt: "Acquire the left kidney long-axis view".into(),
            state: vec![0.4, -0.1, 0.3, 3.1, 0.0, -1.5],
            side_camera: Some(Image::new(2, 3, 3, (0..18).collect()).unwrap()),
            wrist_camera: None,
            ultrasound: Some(Image::new(4, 2, 3, (0..24).map(|i| 255 - i).collect()).unwrap()),
            wrench: [0.0; 6],
        }
    }

    #[test]
    fn observations_round_trip_with_us_vla_keys() {
        let keys = ObservationKeys::default();
        let bytes = encode_observation(&observation(), &keys).unwrap();
        assert_eq!(bytes, pack(&observation_value(&observation(), &keys)));
        let value = unpack(&bytes, &Limits::default()).unwrap();
        for key in ["state", "side_camera", "ultrasound_camera", "prompt"] {
            assert!(get(&value, key).is_some(), "{key}");
        }
        assert!(get(&value, "wrist_camera").is_none());
        let back = decode_observation(&value, &keys, 4, 0.25).unwrap();
        assert_eq!(back, observation());
    }

    #[test]
    fn replies_accept_f4_and_f8() {
        let actions = vec![vec![0.5, -0.25, 1.0, 0.0, 3.0, -3.0]; 50];
        for dtype in [Dtype::F32, Dtype::F64] {
            let timing = Timing {
                policy_infer_ms: Some(1.5),
                server_infer_ms: Some(2.0),
                prev_total_ms: None,
            };
            let bytes = encode_reply(&actions, dtype, &timing).unwrap();
            let reply = decode_reply(&unpack(&bytes, &Limits::default()).unwrap()).unwrap();
            assert_eq!(reply.actions, actions);
            assert_eq!(reply.dtype, dtype);
            assert_eq!(reply.timing, timing);
        }
        assert!(encode_reply(&actions, Dtype::U8, &Timing::default()).is_err());
    }

    #[test]
    fn bad_replies_and_requests_are_refused() {
        let limits = Limits::default();
        let ints = NdArray::new(Dtype::I32, vec![1, 2], vec![0; 8])
            .unwrap()
            .to_value();
        let reply = |v: Value| decode_reply(&Value::Map(vec![(Value::from("actions"), v)]));
        assert!(matches!(reply(ints), Err(CodecError::Array { .. })));
        let cube = NdArray::from_f32(vec![1, 1, 1], &[0.0]).unwrap().to_value();
        assert!(matches!(reply(cube), Err(CodecError::Array { .. })));
        assert!(matches!(
            reply(Value::from("nope")),
            Err(CodecError::Field { .. })
        ));
        assert_eq!(
            decode_reply(&Value::Map(vec![])),
            Err(CodecError::Missing("actions".into()))
        );

        let keys = ObservationKeys::default();
        let mut value =
            unpack(&encode_observation(&observation(), &keys).unwrap(), &limits).unwrap();
        if let Value::Map(entries) = &mut value {
            entries.retain(|(k, _)| k.as_str() != Some("state"));
        }
        assert_eq!(
            decode_observation(&value, &keys, 0, 0.0),
            Err(CodecError::Missing("state".into()))
        );
        let grey_float = NdArray::from_f32(vec![2, 2], &[0.0; 4]).unwrap().to_value();
        let request = Value::Map(vec![
            (
                Value::from("state"),
                Value::Array(vec![Value::from(1.0), Value::from(2)]),
            ),
            (Value::from("side_camera"), grey_float),
        ]);
        let e = decode_observation(&request, &keys, 0, 0.0).unwrap_err();
        assert!(
            e.to_string().contains("side_camera") && e.to_string().contains("|u1"),
            "{e}"
        );
        assert!(decode_observation(&Value::from(1), &keys, 0, 0.0).is_err());
        let _ = pack(&request);
    }

    #[test]
    fn channels_first_images_are_transposed() {
        let chw = NdArray {
            dtype: Dtype::U8,
            shape: vec![3, 2, 5],
            data: (0..30).collect(),
        };
        let img = image(&chw.to_value(), "x").unwrap();
        assert_eq!((img.height, img.width, img.channels), (2, 5, 3));
        for p in 0..10 {
            for ch in 0..3 {
                assert_eq!(img.data[p * 3 + ch] as usize, ch * 10 + p);
            }
        }
    }

    #[test]
    fn metadata_round_trips() {
        let info = PolicyInfo {
            name: "hold".into(),
            version: "1".into(),
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            chunk_length: 50,
            weights_sha256: None,
        };
        let meta = parse_metadata(&metadata_value(&info, &ObservationKeys::default()));
        assert_eq!(meta.name.as_deref(), Some("hold"));
        assert_eq!(meta.convention, Some(info.convention));
        assert_eq!(meta.chunk_length, Some(50));
        assert_eq!(
            parse_metadata(&Value::Map(vec![])),
            ServerMetadata::default()
        );
    }

    proptest! {
        #[test]
        fn arbitrary_messages_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            if let Ok(v) = unpack(&bytes, &Limits::default()) {
                let _ = decode_reply(&v);
                let _ = decode_observation(&v, &ObservationKeys::default(), 0, 0.0);
                let _ = parse_metadata(&v);
            }
        }

        #[test]
        fn reply_shapes_round_trip(rows in 1usize..60, width in 1usize..8, f4 in any::<bool>()) {
            let actions: Vec<Vec<f64>> = (0..rows).map(|r| (0..width).map(|c| (r * width + c) as f64 * 0.125).collect()).collect();
            let dtype = if f4 { Dtype::F32 } else { Dtype::F64 };
            let bytes = encode_reply(&actions, dtype, &Timing::default()).unwrap();
            let reply = decode_reply(&unpack(&bytes, &Limits::default()).unwrap()).unwrap();
            prop_assert_eq!(reply.actions, actions);
        }
    }
}
