//! The openpi policy-server frames (`shared/reference/openpi-protocol.md`):
//! one msgpack map per observation, with numpy arrays in msgpack-numpy
//! form, read through a [`KeyMap`] onto the model's cameras and state. The
//! DreamZero/RoboArena keys `endpoint` (`infer` | `reset`) and `session_id`
//! and the optional `step` (exactly-once retries) are read here too.

use rmpv::ValueRef;

use crate::error::{invalid, WireError};
use crate::msgpack_numpy as mpn;
use crate::observation::{WireImage, WireImageData, WireObservation};

/// Where a model camera's image comes from in an openpi observation.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraKey {
    /// Path of keys into the observation map, e.g. `["images", "cam_high"]`.
    pub path: Vec<String>,
    /// The array is CHW (ALOHA) rather than HWC.
    pub chw: bool,
}

/// How openpi observation keys map onto the model's cameras and state.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyMap {
    /// Preset name.
    pub name: String,
    /// One source per model camera, in the model's camera order.
    pub cameras: Vec<CameraKey>,
    /// Keys whose values are concatenated into the state vector.
    pub state: Vec<String>,
}

impl KeyMap {
    /// A built-in preset, for a model with `n_cameras` cameras.
    pub fn preset(name: &str, n_cameras: usize) -> Result<KeyMap, String> {
        let key = |p: &str, chw: bool| CameraKey {
            path: p.split('.').map(str::to_string).collect(),
            chw,
        };
        let (cams, state): (Vec<CameraKey>, Vec<&str>) = match name {
            "libero" => (
                vec![
                    key("observation/image", false),
                    key("observation/wrist_image", false),
                ],
                vec!["observation/state"],
            ),
            "aloha" => (
                ["cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low"]
                    .iter()
                    .map(|c| key(&format!("images.{c}"), true))
                    .collect(),
                vec!["state"],
            ),
            "droid" => (
                vec![
                    key("observation/exterior_image_1_left", false),
                    key("observation/wrist_image_left", false),
                ],
                vec!["observation/joint_position", "observation/gripper_position"],
            ),
            other => {
                return Err(format!(
                    "openpi preset `{other}`: expected libero, aloha or droid"
                ))
            }
        };
        if cams.len() < n_cameras {
            return Err(format!(
                "openpi preset `{name}` provides {} cameras, the model has {n_cameras}",
                cams.len()
            ));
        }
        Ok(KeyMap {
            name: name.to_string(),
            cameras: cams.into_iter().take(n_cameras).collect(),
            state: state.into_iter().map(str::to_string).collect(),
        })
    }
}

impl KeyMap {
    /// Parses a custom key map for the model's `cameras`:
    /// `CAMERA=PATH[:chw],…,state=KEY[+KEY…]`, where PATH is a dotted key path
    /// into the observation (e.g. `images.cam_high`), `:chw` marks CHW arrays,
    /// and the state keys are concatenated in order. Every model camera and
    /// the state must be given.
    pub fn parse(spec: &str, cameras: &[String]) -> Result<KeyMap, String> {
        let mut map: Vec<(String, CameraKey)> = Vec::new();
        let mut state: Option<Vec<String>> = None;
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (name, src) = part
                .split_once('=')
                .ok_or_else(|| format!("openpi key map: `{part}` is not NAME=KEY"))?;
            if name == "state" {
                state = Some(src.split('+').map(str::to_string).collect());
                continue;
            }
            if !cameras.iter().any(|c| c == name) {
                return Err(format!(
                    "openpi key map: `{name}` is not a camera of the model {cameras:?}"
                ));
            }
            let (path, chw) = match src.strip_suffix(":chw") {
                Some(p) => (p, true),
                None => (src, false),
            };
            map.push((
                name.to_string(),
                CameraKey {
                    path: path.split('.').map(str::to_string).collect(),
                    chw,
                },
            ));
        }
        let cams = cameras
            .iter()
            .map(|c| {
                map.iter()
                    .find(|(n, _)| n == c)
                    .map(|(_, k)| k.clone())
                    .ok_or_else(|| format!("openpi key map: camera `{c}` is not mapped"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(KeyMap {
            name: "custom".into(),
            cameras: cams,
            state: state.ok_or("openpi key map: `state=KEY[+KEY…]` is missing")?,
        })
    }
}

/// What a frame asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    /// An observation to act on (the default).
    Infer,
    /// End the connection's episode.
    Reset,
}

/// One parsed frame; it borrows the message bytes.
#[derive(Debug)]
pub struct Frame<'a> {
    root: ValueRef<'a>,
}

/// Parses a frame: a msgpack map (untrusted input: fuzzed by `fuzz/`).
pub fn parse(bytes: &[u8]) -> Result<Frame<'_>, WireError> {
    let root = mpn::from_bytes(bytes).map_err(|e| invalid(e.0))?;
    if mpn::as_map(&root).is_none() {
        return Err(invalid("observation: expected a msgpack map"));
    }
    Ok(Frame { root })
}

impl<'a> Frame<'a> {
    fn map(&self) -> &[(ValueRef<'a>, ValueRef<'a>)] {
        mpn::as_map(&self.root).unwrap_or(&[])
    }

    /// The text at `key`, if it is a string.
    fn string_at(&self, key: &str) -> Option<String> {
        mpn::get(self.map(), key)
            .and_then(mpn::text)
            .map(str::to_string)
    }

    /// `endpoint`: `infer` when absent.
    pub fn endpoint(&self) -> Result<Endpoint, WireError> {
        match self.string_at("endpoint").as_deref() {
            None | Some("infer") => Ok(Endpoint::Infer),
            Some("reset") => Ok(Endpoint::Reset),
            Some(other) => Err(invalid(format!(
                "endpoint: `{other}` is not `infer` or `reset`"
            ))),
        }
    }

    /// The client's `session_id`, if it sent one.
    pub fn session_id(&self) -> Option<String> {
        self.string_at("session_id")
    }

    /// The `prompt`: `None` when absent or nil. A prompt of another type,
    /// not UTF-8 or empty is an error naming `prompt`, never silently the
    /// previous one.
    pub fn prompt(&self) -> Result<Option<String>, WireError> {
        let p = match mpn::get(self.map(), "prompt") {
            None | Some(ValueRef::Nil) => return Ok(None),
            Some(v @ (ValueRef::String(_) | ValueRef::Binary(_))) => {
                mpn::text(v).ok_or_else(|| invalid("prompt: not valid UTF-8"))?
            }
            Some(other) => {
                return Err(invalid(format!(
                    "prompt: expected a string, got {}",
                    mpn::kind(other)
                )))
            }
        };
        if p.trim().is_empty() {
            return Err(invalid("prompt: must not be empty"));
        }
        Ok(Some(p.to_string()))
    }

    /// The optional `step` (exactly-once retries).
    pub fn step(&self) -> Result<Option<u64>, WireError> {
        match mpn::get(self.map(), "step") {
            None | Some(ValueRef::Nil) => Ok(None),
            Some(v) => v.as_u64().map(Some).ok_or_else(|| {
                invalid(format!(
                    "step: expected a non-negative integer, got {}",
                    mpn::kind(v)
                ))
            }),
        }
    }

    /// The observation, read through the key map onto `cameras`, with the
    /// optional real-time chunking keys `prefix_actions` and
    /// `inference_delay` (a plain openpi client sends neither).
    pub fn observation(
        &self,
        keys: &KeyMap,
        cameras: &[String],
    ) -> Result<WireObservation, WireError> {
        let mut obs = observation(self.map(), keys, cameras)?;
        obs.step = self.step()?;
        obs.prefix = crate::msgpack::prefix(self.map())?;
        Ok(obs)
    }
}

fn lookup<'v, 'a>(
    map: &'v [(ValueRef<'a>, ValueRef<'a>)],
    path: &[String],
) -> Option<&'v ValueRef<'a>> {
    let (first, rest) = path.split_first()?;
    let v = mpn::get(map, first)?;
    if rest.is_empty() {
        Some(v)
    } else {
        lookup(mpn::as_map(v)?, rest)
    }
}

/// Reads one camera image: a uint8 ndarray (HWC, or CHW for ALOHA) or encoded bytes.
fn image(field: &str, v: &ValueRef<'_>, chw: bool) -> Result<WireImageData, WireError> {
    if let ValueRef::Binary(b) = v {
        return Ok(WireImageData::Encoded(b.to_vec()));
    }
    let a = mpn::decode(field, v).map_err(|e| invalid(e.0))?;
    let shape = a.shape.clone();
    let data = a.into_u8(field).map_err(|e| invalid(e.0))?;
    match (shape.as_slice(), chw) {
        ([h, w, c], false) => Ok(WireImageData::Raw {
            height: *h,
            width: *w,
            channels: *c,
            data,
        }),
        ([c, h, w], true) => {
            let (c, h, w) = (*c, *h, *w);
            let mut hwc = vec![0u8; data.len()];
            for ci in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        hwc[(y * w + x) * c + ci] = data[(ci * h + y) * w + x];
                    }
                }
            }
            Ok(WireImageData::Raw {
                height: h,
                width: w,
                channels: c,
                data: hwc,
            })
        }
        _ => Err(invalid(format!(
            "{field}: expected a 3-D uint8 image ({}), got shape {shape:?}",
            if chw { "CHW" } else { "HWC" }
        ))),
    }
}

/// Converts an openpi observation map with the key map.
pub fn observation(
    map: &[(ValueRef<'_>, ValueRef<'_>)],
    keys: &KeyMap,
    cameras: &[String],
) -> Result<WireObservation, WireError> {
    let mut images = Vec::with_capacity(cameras.len());
    for (cam, src) in cameras.iter().zip(&keys.cameras) {
        let field = src.path.join(".");
        let v = lookup(map, &src.path).ok_or_else(|| {
            invalid(format!(
                "{field}: missing (model camera `{cam}`, key map `{}`)",
                keys.name
            ))
        })?;
        images.push(WireImage {
            camera: cam.clone(),
            data: image(&field, v, src.chw)?,
        });
    }
    let mut state = Vec::new();
    for k in &keys.state {
        let v = mpn::get(map, k)
            .ok_or_else(|| invalid(format!("{k}: missing (key map `{}`)", keys.name)))?;
        state.extend(mpn::numbers(k, v).map_err(|e| invalid(e.0))?);
    }
    Ok(WireObservation {
        images,
        state,
        client_timestamp: None,
        step: None,
        prefix: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rmpv::Value;

    #[test]
    fn aloha_chw_images_are_transposed() {
        // 3 x 1 x 2 CHW: channel planes [1,2], [3,4], [5,6].
        let v = mpn::encode_u8(&[3, 1, 2], vec![1, 2, 3, 4, 5, 6]);
        match image("images.cam_high", &v.as_ref(), true).unwrap() {
            WireImageData::Raw {
                height,
                width,
                channels,
                data,
            } => {
                assert_eq!((height, width, channels), (1, 2, 3));
                assert_eq!(data, vec![1, 3, 5, 2, 4, 6]);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn presets_map_keys_and_name_missing_ones() {
        let keys = KeyMap::preset("droid", 2).unwrap();
        let cams = vec!["front".to_string(), "wrist".to_string()];
        let img = mpn::encode_u8(&[4, 4, 3], vec![0; 48]);
        let map = vec![
            (
                Value::from("observation/exterior_image_1_left"),
                img.clone(),
            ),
            (Value::from("observation/wrist_image_left"), img),
            (
                Value::from("observation/joint_position"),
                mpn::encode_f32(&[7], &[1.0; 7]),
            ),
            (
                Value::from("observation/gripper_position"),
                mpn::encode_f32(&[1], &[0.5]),
            ),
        ];
        let owned = Value::Map(map);
        let root = owned.as_ref();
        let map = mpn::as_map(&root).unwrap();
        let o = observation(map, &keys, &cams).unwrap();
        assert_eq!(o.state.len(), 8);
        assert_eq!(o.images[1].camera, "wrist");
        let e = observation(&map[1..], &keys, &cams).unwrap_err();
        assert!(
            e.to_string()
                .contains("observation/exterior_image_1_left: missing"),
            "{e}"
        );
        assert!(KeyMap::preset("robomimic", 2).is_err());
    }

    #[test]
    fn custom_key_maps_parse_and_name_their_mistakes() {
        let cams = vec!["front".to_string(), "wrist".to_string()];
        let k = KeyMap::parse(
            "front=images.cam_high:chw, wrist=obs/wrist, state=joints+gripper",
            &cams,
        )
        .unwrap();
        assert_eq!(k.cameras[0].path, vec!["images", "cam_high"]);
        assert!(k.cameras[0].chw && !k.cameras[1].chw);
        assert_eq!(k.state, vec!["joints", "gripper"]);
        assert!(KeyMap::parse("front=a,state=s", &cams)
            .unwrap_err()
            .contains("`wrist` is not mapped"));
        assert!(KeyMap::parse("front=a,wrist=b", &cams)
            .unwrap_err()
            .contains("state"));
        assert!(KeyMap::parse("side=a,front=a,wrist=b,state=s", &cams)
            .unwrap_err()
            .contains("`side`"));
        assert!(KeyMap::parse("front", &cams)
            .unwrap_err()
            .contains("NAME=KEY"));
    }

    #[test]
    fn frame_keys_are_typed_and_named_in_errors() {
        let frame = |pairs: Vec<(Value, Value)>| mpn::to_bytes(&Value::Map(pairs));
        let b = frame(vec![(Value::from("prompt"), Value::from(3u64))]);
        assert_eq!(
            parse(&b).unwrap().prompt().unwrap_err().to_string(),
            "prompt: expected a string, got an integer"
        );
        let b = frame(vec![(Value::from("prompt"), Value::from("  "))]);
        assert_eq!(
            parse(&b).unwrap().prompt().unwrap_err().to_string(),
            "prompt: must not be empty"
        );
        let b = frame(vec![
            (Value::from("prompt"), Value::Binary(b"pick".to_vec())),
            (Value::from("step"), Value::from(2u64)),
        ]);
        let f = parse(&b).unwrap();
        assert_eq!(
            (
                f.prompt().unwrap().as_deref(),
                f.step().unwrap(),
                f.endpoint().unwrap()
            ),
            (Some("pick"), Some(2), Endpoint::Infer)
        );
        let b = frame(vec![
            (Value::from("step"), Value::from(-2i64)),
            (Value::from("endpoint"), Value::from("stop")),
        ]);
        let f = parse(&b).unwrap();
        assert!(f
            .step()
            .unwrap_err()
            .to_string()
            .starts_with("step: expected a non-negative integer"));
        assert_eq!(
            f.endpoint().unwrap_err().to_string(),
            "endpoint: `stop` is not `infer` or `reset`"
        );
        assert!(parse(&mpn::to_bytes(&Value::from(1u64)))
            .unwrap_err()
            .to_string()
            .contains("expected a msgpack map"));
    }
}
