//! What each fuzz target does with one input, in one place: the cargo-fuzz
//! targets of `fuzz/` call these, and `tests/fuzz_corpus.rs` replays every
//! committed corpus and regression input through them in the test suite.
//!
//! Each function decodes untrusted bytes the way a front end does, then
//! converts and validates the observation as `PolicyCore::act` does (image
//! decoding, resizing, the size limits, the model's own checks), with
//! resizing on and off. Any outcome is fine except a panic, an abort, a hang
//! or unbounded memory.

use adawam_api::http::{create_from_body, Format};
use adawam_models::ModelConfig;
use adawam_proto::v1 as pb;
use adawam_wire::json::act_from_json;
use adawam_wire::msgpack::act_from_msgpack;
use adawam_wire::msgpack_numpy as mpn;
use adawam_wire::observation::{decode_image, to_model, WireImageData, WireObservation};
use adawam_wire::openpi::{self as frames, KeyMap};
use prost::Message;

/// What a target does with one input.
pub type Target = fn(&[u8]);

/// The targets, by name (the names of `fuzz/fuzz_targets/*.rs`).
pub const TARGETS: &[(&str, Target)] = &[
    ("msgpack_numpy", msgpack_numpy),
    ("json_observation", json_observation),
    ("proto_observation", proto_observation),
    ("image_decode", image_decode),
    ("openpi_frame", openpi_frame),
];

/// The tiny model's config: the spec observations are checked against.
pub fn config() -> &'static ModelConfig {
    static CFG: std::sync::OnceLock<ModelConfig> = std::sync::OnceLock::new();
    CFG.get_or_init(adawam_models::presets::tiny)
}

/// Longest image side the targets allow: small, so a claimed huge image is
/// refused fast rather than allocated.
pub const MAX_DIM: u32 = 512;

/// Converts and validates a decoded observation.
pub fn check_observation(obs: WireObservation) {
    let cfg = config();
    for resize in [true, false] {
        if let Ok(o) = to_model(obs.clone(), &cfg.observation, resize, MAX_DIM) {
            let _ = adawam_models::observation::prepare(cfg, &o);
        }
    }
}

/// msgpack-numpy: parsing, array decoding and number conversion, and the
/// HTTP API's msgpack act and create-session bodies built on them.
pub fn msgpack_numpy(data: &[u8]) {
    if let Ok(v) = mpn::from_bytes(data) {
        if let Ok(a) = mpn::decode("x", &v) {
            let _ = a.to_f32("x");
            let _ = a.into_u8("x");
        }
        let _ = mpn::numbers("x", &v);
        // Whatever parsed must encode back.
        let _ = mpn::to_bytes(&v.to_owned());
    }
    let _ = create_from_body(Format::Msgpack, data);
    if let Ok(obs) = act_from_msgpack(data) {
        check_observation(obs);
    }
}

/// The HTTP API's JSON bodies: act (base64 or raw images, state) and
/// create-session.
pub fn json_observation(data: &[u8]) {
    let _ = create_from_body(Format::Json, data);
    if let Ok(obs) = act_from_json(data) {
        check_observation(obs);
    }
}

/// gRPC: a protobuf ActRequest as tonic decodes it, converted to an
/// observation; and a CreateSessionRequest.
pub fn proto_observation(data: &[u8]) {
    if let Ok(req) = pb::ActRequest::decode(data) {
        if let Ok(obs) = adawam_wire::protobuf::observation_from_pb(req.observation, req.step) {
            check_observation(obs);
        }
    }
    let _ = pb::CreateSessionRequest::decode(data);
}

/// Image decoding and validation: PNG/JPEG bytes under the dimension and
/// allocation limits, and a raw pixel buffer whose first 6 bytes claim its
/// shape (u16 height, width, channels).
pub fn image_decode(data: &[u8]) {
    let _ = decode_image("front", data, MAX_DIM);
    let cfg = config();
    // The fuzzed image as the first camera, valid raw images for the others
    // (the camera set is checked before anything is decoded).
    let with = |data: WireImageData| {
        let mut obs = WireObservation::uniform(&cfg.observation, 7);
        obs.images[0].data = data;
        obs
    };
    check_observation(with(WireImageData::Encoded(data.to_vec())));
    if data.len() >= 6 {
        let dim = |i: usize| usize::from(u16::from_le_bytes([data[i], data[i + 1]]));
        check_observation(with(WireImageData::Raw {
            height: dim(0),
            width: dim(2),
            channels: dim(4) % 8,
            data: data[6..].to_vec(),
        }));
    }
}

/// openpi WebSocket frames: a msgpack observation map, its keys, and the
/// observation read through each preset key map (LIBERO, ALOHA's CHW
/// images, DROID).
pub fn openpi_frame(data: &[u8]) {
    let Ok(frame) = frames::parse(data) else {
        return;
    };
    let _ = (frame.endpoint(), frame.session_id(), frame.prompt());
    let cameras = &config().observation.cameras;
    for preset in ["libero", "aloha", "droid"] {
        let Ok(keys) = KeyMap::preset(preset, cameras.len()) else {
            continue;
        };
        if let Ok(obs) = frame.observation(&keys, cameras) {
            check_observation(obs);
        }
    }
}
