//! Observations as they arrive on the wire, and their conversion into the
//! model's [`Observation`]: PNG/JPEG decoding with the `image` crate, raw
//! uint8 HWC buffers, and resizing to the model's resolution (or rejection,
//! if the server is configured so). The model then checks the camera set,
//! the state length and finiteness ([`adawam_models::AdaWam::prepare`]).

use std::io::Cursor;

use adawam_models::config::ObservationSpec;
use adawam_models::{ImageU8, Observation};

use crate::error::ServeError;

/// Largest image accepted, in pixels, checked from the header before decoding.
pub const MAX_IMAGE_PIXELS: u64 = 4096 * 4096;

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
}

fn decode(camera: &str, bytes: &[u8]) -> Result<image::RgbImage, ServeError> {
    let bad =
        |what: String| ServeError::InvalidArgument(format!("observation.images.{camera}: {what}"));
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| bad(format!("cannot read image: {e}")))?;
    if reader.format().is_none() {
        return Err(bad("cannot decode image: not a PNG or JPEG file".into()));
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| bad(format!("cannot decode image: {e}")))?;
    if u64::from(w) * u64::from(h) > MAX_IMAGE_PIXELS {
        return Err(bad(format!(
            "image is {h}x{w}, larger than the limit of {MAX_IMAGE_PIXELS} pixels"
        )));
    }
    let img =
        image::load_from_memory(bytes).map_err(|e| bad(format!("cannot decode image: {e}")))?;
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

/// Converts to the model's observation. With `resize`, images of another
/// resolution are resized to the spec's; without, they pass through and the
/// model rejects them by size.
pub fn to_model(
    wire: WireObservation,
    spec: &ObservationSpec,
    resize_images: bool,
) -> Result<Observation, ServeError> {
    let (h, w) = (spec.image_height, spec.image_width);
    let mut images = Vec::with_capacity(wire.images.len());
    for img in wire.images {
        let converted = match img.data {
            WireImageData::Encoded(bytes) => {
                let rgb = decode(&img.camera, &bytes)?;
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
                if (height as u64) * (width as u64) > MAX_IMAGE_PIXELS {
                    return Err(ServeError::InvalidArgument(format!(
                        "observation.images.{}: image is {height}x{width}, larger than the limit of {MAX_IMAGE_PIXELS} pixels",
                        img.camera
                    )));
                }
                if resize_images
                    && needs_resize
                    && channels == 3
                    && data.len() == height * width * 3
                {
                    match image::RgbImage::from_raw(width as u32, height as u32, data) {
                        Some(rgb) => resize(rgb, h, w),
                        None => {
                            return Err(ServeError::InvalidArgument(format!(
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
pub fn encode_png(img: &ImageU8) -> Result<Vec<u8>, ServeError> {
    let rgb = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .ok_or_else(|| ServeError::Internal("dream frame buffer has the wrong length".into()))?;
    let mut out = Cursor::new(Vec::new());
    rgb.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| ServeError::Internal(format!("PNG encoding failed: {e}")))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ObservationSpec {
        adawam_models::presets::tiny().observation
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 3]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn wire(data: WireImageData) -> WireObservation {
        WireObservation {
            images: vec![WireImage {
                camera: "front".into(),
                data,
            }],
            state: vec![0.0; 8],
            client_timestamp: None,
        }
    }

    #[test]
    fn encoded_images_decode_and_resize() {
        let o = to_model(wire(WireImageData::Encoded(png(100, 50))), &spec(), true).unwrap();
        assert_eq!((o.images[0].1.height, o.images[0].1.width), (64, 64));
        let o = to_model(wire(WireImageData::Encoded(png(100, 50))), &spec(), false).unwrap();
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
        let o = to_model(wire(raw), &spec(), true).unwrap();
        assert_eq!(o.images[0].1.data.len(), 64 * 64 * 3);
        let e = to_model(
            wire(WireImageData::Encoded(b"GIF89a nope".to_vec())),
            &spec(),
            true,
        )
        .unwrap_err();
        assert!(e.to_string().contains("observation.images.front"), "{e}");
        let e = to_model(
            wire(WireImageData::Encoded(vec![0x89, b'P', b'N', b'G', 0, 0])),
            &spec(),
            true,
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
}
