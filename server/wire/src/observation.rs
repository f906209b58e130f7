//! Observations as they arrive on the wire, and their conversion into the
//! model's [`Observation`]: PNG/JPEG decoding with the `image` crate, raw
//! uint8 HWC buffers, and resizing to the model's resolution (or rejection,
//! if the server is configured so). The model then checks the camera set,
//! the state length and finiteness ([`adawam_models::AdaWam::prepare`]).

use std::io::Cursor;

use adawam_models::config::{ActionSpec, ObservationSpec};
use adawam_models::realtime_chunking::ActionPrefix;
use adawam_models::{ImageU8, Observation};

use crate::error::WireError;

/// Default of `--max-image-dim`: the longest image side accepted, in pixels.
pub const DEFAULT_MAX_IMAGE_DIM: u32 = 4096;

/// The pixels of one camera image, as sent.
#[derive(Debug, Clone, PartialEq)]
pub enum WireImageData {
    /// PNG or JPEG file bytes.
    Encoded(Vec<u8>),
    /// uint8 pixels, row-major HWC.
    Raw {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// Channels.
        channels: usize,
        /// `height * width * channels` bytes.
        data: Vec<u8>,
    },
}

/// One camera image.
#[derive(Debug, Clone, PartialEq)]
pub struct WireImage {
    /// Camera name.
    pub camera: String,
    /// Its pixels.
    pub data: WireImageData,
}

/// An observation as sent by any API.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct WireObservation {
    /// Camera images.
    pub images: Vec<WireImage>,
    /// Proprio state.
    pub state: Vec<f32>,
    /// Echoed back in the chunk.
    pub client_timestamp: Option<f64>,
    /// The episode step the client expects this request to compute (the
    /// session's step before it), for exactly-once retries; `None`: the
    /// next step, whatever it is.
    pub step: Option<u64>,
    /// Real-time chunking: the actions the robot will still execute from
    /// its previous chunk, and the inference delay.
    pub prefix: Option<WirePrefix>,
}

/// The real-time chunking fields of a request, as sent: `prefix_actions`
/// and `inference_delay`. [`check_prefix`] checks them against the model's
/// chunk.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct WirePrefix {
    /// `prefix_actions`, row-major.
    pub actions: Vec<f32>,
    /// Values per row, where the format sends rows (JSON, msgpack, openpi);
    /// `None` for a flat list (protobuf).
    pub width: Option<usize>,
    /// `inference_delay` as sent (absent: 0).
    pub delay: i64,
}

impl WirePrefix {
    /// The prefix fields of a request: `None` when neither is given; an
    /// `inference_delay` without `prefix_actions` is an error naming it.
    pub fn from_fields(
        actions: Option<(Vec<f32>, Option<usize>)>,
        delay: Option<i64>,
    ) -> Result<Option<WirePrefix>, WireError> {
        match (actions, delay) {
            (None, None) => Ok(None),
            (None, Some(_)) => Err(WireError::Invalid(
                "inference_delay: given without prefix_actions".into(),
            )),
            (Some((actions, width)), delay) => Ok(Some(WirePrefix {
                actions,
                width,
                delay: delay.unwrap_or(0),
            })),
        }
    }
}

/// Checks a real-time chunking prefix against the model's chunk (`H`
/// actions of `A` values): 1 to `H` rows of `A` finite values, and a delay
/// `0 ≤ d < H`, at most the number of rows. Every error names its field.
pub fn check_prefix(p: &WirePrefix, action: &ActionSpec) -> Result<ActionPrefix, WireError> {
    let bad = |m: String| Err(WireError::Invalid(m));
    let (h, a) = (action.chunk_len, action.action_dim.max(1));
    if let Some(w) = p.width.filter(|_| !p.actions.is_empty()) {
        if w != a {
            return bad(format!(
                "prefix_actions: rows of {w} values, the model's actions have {a}"
            ));
        }
    }
    if p.actions.is_empty() || p.actions.len() % a != 0 {
        return bad(format!(
            "prefix_actions: {} values, expected 1 to {h} rows of {a} (row-major)",
            p.actions.len()
        ));
    }
    let rows = p.actions.len() / a;
    if rows > h {
        return bad(format!(
            "prefix_actions: {rows} rows, more than the chunk's {h} actions"
        ));
    }
    if let Some(e) = p.actions.iter().position(|x| !x.is_finite()) {
        return bad(format!(
            "prefix_actions[{}][{}]: {} is not finite",
            e / a,
            e % a,
            p.actions[e]
        ));
    }
    if p.delay < 0 {
        return bad(format!("inference_delay: {} is negative", p.delay));
    }
    let delay = p.delay as usize;
    if delay >= h {
        return bad(format!(
            "inference_delay: {delay} is not shorter than the chunk ({h} actions)"
        ));
    }
    if delay > rows {
        return bad(format!(
            "inference_delay: {delay} is more than the {rows} rows of prefix_actions"
        ));
    }
    Ok(ActionPrefix {
        actions: p.actions.clone(),
        rows,
        delay,
    })
}

impl WireObservation {
    /// An observation of `spec`: every camera a raw image of its size
    /// filled with `fill`, the state zero (warm-up, fuzzing).
    pub fn uniform(spec: &ObservationSpec, fill: u8) -> WireObservation {
        WireObservation {
            images: spec
                .cameras
                .iter()
                .map(|c| {
                    let (height, width) = spec.size_of(c);
                    WireImage {
                        camera: c.clone(),
                        data: WireImageData::Raw {
                            height,
                            width,
                            channels: 3,
                            data: vec![fill; height * width * 3],
                        },
                    }
                })
                .collect(),
            state: vec![0.0; spec.state_dim],
            client_timestamp: None,
            step: None,
            prefix: None,
        }
    }
}

fn too_large(camera: &str, h: u64, w: u64, max_dim: u32) -> WireError {
    WireError::Invalid(format!(
        "observation.images.{camera}: image is {h}x{w}, larger than the limit of {max_dim} pixels a side (--max-image-dim)"
    ))
}

/// Decodes a PNG or JPEG file. Its dimensions are read from the header and
/// checked against `max_dim` before any pixel is decoded, and the decoder
/// runs under the same limits (and a matching allocation cap), so a small
/// file that claims a huge image (a decompression bomb) is refused cheaply.
pub fn decode_image(
    camera: &str,
    bytes: &[u8],
    max_dim: u32,
) -> Result<image::RgbImage, WireError> {
    let bad = |what: String| WireError::Invalid(format!("observation.images.{camera}: {what}"));
    let open = |size_limits: bool| {
        let mut reader = image::ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| bad(format!("cannot read image: {e}")))?;
        match reader.format() {
            Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
            _ => return Err(bad("cannot decode image: not a PNG or JPEG file".into())),
        }
        let mut limits = image::Limits::default();
        if size_limits {
            limits.max_image_width = Some(max_dim);
            limits.max_image_height = Some(max_dim);
        }
        // RGBA16 of the largest image allowed, plus room for the decoder.
        limits.max_alloc = Some(u64::from(max_dim) * u64::from(max_dim) * 8 + (64 << 20));
        reader.limits(limits);
        Ok(reader)
    };
    // The header alone (no pixel buffer), to name the size in the error.
    let (w, h) = open(false)?.into_dimensions().map_err(|e| match e {
        image::ImageError::Limits(_) => bad(format!(
            "image is larger than the limit of {max_dim} pixels a side (--max-image-dim)"
        )),
        e => bad(format!("cannot decode image: {e}")),
    })?;
    if w > max_dim || h > max_dim {
        return Err(too_large(camera, h.into(), w.into(), max_dim));
    }
    let img = open(true)?.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => bad(format!(
            "image is {h}x{w}: decoding it would exceed the memory limit for images of {max_dim} pixels a side"
        )),
        e => bad(format!("cannot decode image: {e}")),
    })?;
    Ok(img.to_rgb8())
}

fn resize(img: image::RgbImage, h: usize, w: usize) -> ImageU8 {
    let img = if img.height() as usize == h && img.width() as usize == w {
        img
    } else {
        image::imageops::resize(
            &img,
            w as u32,
            h as u32,
            image::imageops::FilterType::Triangle,
        )
    };
    ImageU8 {
        height: h,
        width: w,
        channels: 3,
        data: img.into_raw(),
    }
}

/// The structural checks, before any pixel is decoded: every image names
/// a camera of the spec, once, and every camera of the spec has an image.
/// So a request holds at most one image per camera, and (with the
/// per-image `max_dim` checked from each header) at most `cameras ×
/// max_dim²` pixels: a body of hundreds of small images that each claim a
/// huge size is refused here, without decoding one.
pub fn check_cameras(wire: &WireObservation, spec: &ObservationSpec) -> Result<(), WireError> {
    let bad = |e: adawam_models::ObservationError| WireError::Invalid(e.to_string());
    for (i, img) in wire.images.iter().enumerate() {
        if !spec.cameras.contains(&img.camera) {
            return Err(bad(adawam_models::ObservationError::UnknownCamera {
                camera: img.camera.clone(),
                expected: spec.cameras.clone(),
            }));
        }
        if wire.images[..i].iter().any(|o| o.camera == img.camera) {
            return Err(bad(adawam_models::ObservationError::DuplicateCamera {
                camera: img.camera.clone(),
            }));
        }
    }
    if let Some(missing) = spec
        .cameras
        .iter()
        .find(|c| !wire.images.iter().any(|i| &i.camera == *c))
    {
        return Err(bad(adawam_models::ObservationError::MissingCamera {
            camera: missing.clone(),
            expected: spec.cameras.clone(),
        }));
    }
    Ok(())
}

/// Converts to the model's observation: [`check_cameras`], then
/// [`decode_checked`].
pub fn to_model(
    wire: WireObservation,
    spec: &ObservationSpec,
    resize_images: bool,
    max_dim: u32,
) -> Result<Observation, WireError> {
    check_cameras(&wire, spec)?;
    decode_checked(wire, spec, resize_images, max_dim)
}

/// Decodes an observation that passed [`check_cameras`]. With `resize`,
/// images of another resolution are resized to their camera's size;
/// without, they pass through and the model rejects them by size. No image
/// side may exceed `max_dim` pixels. CPU work: call it off the async workers.
pub fn decode_checked(
    wire: WireObservation,
    spec: &ObservationSpec,
    resize_images: bool,
    max_dim: u32,
) -> Result<Observation, WireError> {
    let mut images = Vec::with_capacity(wire.images.len());
    for img in wire.images {
        let (h, w) = spec.size_of(&img.camera);
        let converted = match img.data {
            WireImageData::Encoded(bytes) => {
                let rgb = decode_image(&img.camera, &bytes, max_dim)?;
                if resize_images {
                    resize(rgb, h, w)
                } else {
                    let (ih, iw) = (rgb.height() as usize, rgb.width() as usize);
                    ImageU8 {
                        height: ih,
                        width: iw,
                        channels: 3,
                        data: rgb.into_raw(),
                    }
                }
            }
            WireImageData::Raw {
                height,
                width,
                channels,
                data,
            } => {
                let needs_resize = (height, width) != (h, w);
                if height == 0 || width == 0 {
                    return Err(WireError::Invalid(format!(
                        "observation.images.{}: image is {height}x{width}: an image needs at least one row and one column",
                        img.camera
                    )));
                }
                if height > max_dim as usize || width > max_dim as usize {
                    return Err(too_large(&img.camera, height as u64, width as u64, max_dim));
                }
                if resize_images
                    && needs_resize
                    && channels == 3
                    && data.len() == height * width * 3
                {
                    match image::RgbImage::from_raw(width as u32, height as u32, data) {
                        Some(rgb) => resize(rgb, h, w),
                        None => {
                            return Err(WireError::Invalid(format!(
                            "observation.images.{}: pixel buffer does not match {height}x{width}x3",
                            img.camera
                        )))
                        }
                    }
                } else {
                    // The model checks channels, length and size and names the problem.
                    ImageU8 {
                        height,
                        width,
                        channels,
                        data,
                    }
                }
            }
        };
        images.push((img.camera, converted));
    }
    Ok(Observation {
        images,
        state: wire.state,
    })
}

/// Encodes an RGB image as PNG.
pub fn encode_png(img: &ImageU8) -> Result<Vec<u8>, WireError> {
    let rgb = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .ok_or_else(|| WireError::Encode("dream frame buffer has the wrong length".into()))?;
    let mut out = Cursor::new(Vec::new());
    rgb.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| WireError::Encode(format!("PNG encoding failed: {e}")))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ObservationSpec {
        // The tiny model's spec with its first camera only: the tests
        // below send one image.
        let mut spec = adawam_models::presets::tiny().observation;
        spec.cameras.truncate(1);
        spec
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 3]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn the_camera_set_is_checked_before_any_image_is_decoded() {
        let spec = adawam_models::presets::tiny().observation;
        let img = |camera: &str| WireImage {
            camera: camera.into(),
            // Not an image at all: decoding it would fail with another error.
            data: WireImageData::Encoded(b"not a png".to_vec()),
        };
        let obs = |cams: &[&str]| WireObservation {
            images: cams.iter().map(|c| img(c)).collect(),
            state: vec![],
            client_timestamp: None,
            step: None,
            prefix: None,
        };
        for (cams, want) in [
            (
                &["front", "front"][..],
                "camera `front` appears more than once",
            ),
            (&["front", "side"][..], "side"),
            (&["front"][..], "wrist"),
        ] {
            let e = to_model(obs(cams), &spec, true, 64)
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{cams:?}: {e}");
            assert!(!e.contains("cannot"), "{cams:?} was decoded: {e}");
        }
    }

    #[test]
    fn each_camera_is_resized_to_its_own_size() {
        let spec = ObservationSpec {
            cameras: vec!["head".into(), "left".into()],
            image_height: 256,
            image_width: 320,
            state_dim: 0,
            camera_sizes: Some(vec![[256, 320], [128, 160]]),
        };
        let wire = WireObservation {
            images: ["head", "left"]
                .iter()
                .map(|c| WireImage {
                    camera: c.to_string(),
                    data: WireImageData::Encoded(png(40, 30)),
                })
                .collect(),
            state: vec![],
            client_timestamp: None,
            step: None,
            prefix: None,
        };
        let obs = to_model(wire, &spec, true, 4096).unwrap();
        let sizes: Vec<(usize, usize)> = obs
            .images
            .iter()
            .map(|(_, i)| (i.height, i.width))
            .collect();
        assert_eq!(sizes, [(256, 320), (128, 160)]);
    }

    fn wire(data: WireImageData) -> WireObservation {
        WireObservation {
            images: vec![WireImage {
                camera: "front".into(),
                data,
            }],
            state: vec![0.0; 8],
            client_timestamp: None,
            step: None,
            prefix: None,
        }
    }

    #[test]
    fn encoded_images_decode_and_resize() {
        let o = to_model(
            wire(WireImageData::Encoded(png(100, 50))),
            &spec(),
            true,
            DEFAULT_MAX_IMAGE_DIM,
        )
        .unwrap();
        assert_eq!((o.images[0].1.height, o.images[0].1.width), (64, 64));
        let o = to_model(
            wire(WireImageData::Encoded(png(100, 50))),
            &spec(),
            false,
            DEFAULT_MAX_IMAGE_DIM,
        )
        .unwrap();
        assert_eq!(
            (o.images[0].1.height, o.images[0].1.width),
            (50, 100),
            "no resize: the model will reject it"
        );
    }

    #[test]
    fn raw_images_resize_and_garbage_is_named() {
        let raw = WireImageData::Raw {
            height: 32,
            width: 32,
            channels: 3,
            data: vec![7; 32 * 32 * 3],
        };
        let o = to_model(wire(raw), &spec(), true, DEFAULT_MAX_IMAGE_DIM).unwrap();
        assert_eq!(o.images[0].1.data.len(), 64 * 64 * 3);
        let e = to_model(
            wire(WireImageData::Encoded(b"GIF89a nope".to_vec())),
            &spec(),
            true,
            DEFAULT_MAX_IMAGE_DIM,
        )
        .unwrap_err();
        assert!(e.to_string().contains("observation.images.front"), "{e}");
        let e = to_model(
            wire(WireImageData::Encoded(vec![0x89, b'P', b'N', b'G', 0, 0])),
            &spec(),
            true,
            DEFAULT_MAX_IMAGE_DIM,
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("observation.images.front: cannot decode"),
            "{e}"
        );
    }

    #[test]
    fn png_round_trip() {
        let img = ImageU8::from_fn(4, 5, |r, c| [r as u8, c as u8, 9]);
        let bytes = encode_png(&img).unwrap();
        let back = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!(back.into_raw(), img.data);
    }

    #[test]
    fn oversized_images_are_refused_before_decoding() {
        // A valid PNG header that claims 100000 x 100000 pixels: refused from
        // the header, with no attempt to allocate 30 GB.
        let mut bomb = png(8, 8);
        bomb[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32fast::hash(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = to_model(wire(WireImageData::Encoded(bomb)), &spec(), true, 4096).unwrap_err();
        assert!(
            e.to_string().contains("observation.images.front")
                && e.to_string().contains("4096 pixels a side"),
            "{e}"
        );
        let e = to_model(wire(WireImageData::Encoded(png(65, 10))), &spec(), true, 64).unwrap_err();
        assert!(e.to_string().contains("10x65"), "{e}");
        let raw = WireImageData::Raw {
            height: 70,
            width: 10,
            channels: 3,
            data: vec![0; 2100],
        };
        let e = to_model(wire(raw), &spec(), true, 64).unwrap_err();
        assert!(e.to_string().contains("70x10"), "{e}");
    }

    #[test]
    fn zero_size_images_are_refused_naming_the_camera() {
        for (h, w) in [(0, 64), (64, 0), (0, 0)] {
            let raw = WireImageData::Raw {
                height: h,
                width: w,
                channels: 3,
                data: Vec::new(),
            };
            for resize in [true, false] {
                let e = to_model(wire(raw.clone()), &spec(), resize, DEFAULT_MAX_IMAGE_DIM)
                    .unwrap_err();
                let msg = e.to_string();
                assert!(
                    msg.contains("observation.images.") && msg.contains(&format!("{h}x{w}")),
                    "{msg}"
                );
                assert!(matches!(e, WireError::Invalid(_)));
            }
        }
    }
}
