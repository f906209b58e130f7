//! Visual encoder E: camera images → latent tokens z_t, and the decoder that
//! turns latents (e.g. dreamed foresight) back into RGB for a person to see.
//!
//! Each camera goes through the same stack of stride-2 4x4 convolutions; the
//! per-camera token grids are concatenated in the order of
//! `observation.cameras`, so a frame has `N = cameras · (H/d) · (W/d)` tokens
//! of `latent_channels` each (d = `2^stages`).
//!
//! [`VisualEncoder::encode_full`] also returns the feature maps of stage
//! `keypoint_stage`, finer than the latent grid, from which the ActionDiT
//! reads its spatial-softmax keypoints.

use tch::nn::{self, Module};
use tch::Tensor;

use crate::config::ModelConfig;

/// The encoder/decoder pair.
#[derive(Debug)]
pub struct VisualEncoder {
    encoder: Vec<nn::Conv2D>,
    to_latent: nn::Conv2D,
    from_latent: nn::Conv2D,
    decoder: Vec<nn::ConvTranspose2D>,
    keypoint_stage: usize,
    cameras: i64,
    grid_h: i64,
    grid_w: i64,
    latent: i64,
}

/// One encoder pass: the latent tokens and the feature maps the
/// ActionDiT's keypoints are read from.
#[derive(Debug)]
pub struct Encoded {
    /// Latent tokens z `[B, N, C]`.
    pub latents: Tensor,
    /// Stage `keypoint_stage`'s output `[B, cameras, channels, h, w]`.
    pub features: Tensor,
}

impl VisualEncoder {
    /// Builds E under `vs` (tensor names `encoder.{i}`, `to_latent`, `from_latent`, `decoder.{i}`).
    pub fn new(vs: nn::Path<'_>, cfg: &ModelConfig) -> Self {
        let ve = &cfg.visual_encoder;
        let stride = nn::ConvConfig {
            stride: 2,
            padding: 1,
            ..Default::default()
        };
        let mut encoder = Vec::new();
        let mut c_in = 3i64;
        for (i, &c) in ve.stages.iter().enumerate() {
            encoder.push(nn::conv2d(&vs / "encoder" / i, c_in, c as i64, 4, stride));
            c_in = c as i64;
        }
        let latent = ve.latent_channels as i64;
        let to_latent = nn::conv2d(&vs / "to_latent", c_in, latent, 1, Default::default());
        let from_latent = nn::conv2d(&vs / "from_latent", latent, c_in, 1, Default::default());
        let up = nn::ConvTransposeConfig {
            stride: 2,
            padding: 1,
            ..Default::default()
        };
        let mut decoder = Vec::new();
        let n = ve.stages.len();
        for i in 0..n {
            let c_out = if i + 1 == n {
                3
            } else {
                ve.stages[n - 2 - i] as i64
            };
            decoder.push(nn::conv_transpose2d(
                &vs / "decoder" / i,
                c_in,
                c_out,
                4,
                up,
            ));
            c_in = c_out;
        }
        let d = cfg.downsample() as i64;
        VisualEncoder {
            keypoint_stage: ve.keypoint_stage,
            encoder,
            to_latent,
            from_latent,
            decoder,
            cameras: cfg.observation.cameras.len() as i64,
            grid_h: cfg.observation.image_height as i64 / d,
            grid_w: cfg.observation.image_width as i64 / d,
            latent,
        }
    }

    /// `images` `[B, cameras, 3, H, W]` in [-1, 1] → latent tokens `[B, N, C]`.
    pub fn encode(&self, images: &Tensor) -> Tensor {
        self.encode_full(images).latents
    }

    /// The latent tokens and stage `keypoint_stage`'s feature maps.
    pub fn encode_full(&self, images: &Tensor) -> Encoded {
        let s = images.size();
        let b = s[0];
        let mut x = images.reshape([b * self.cameras, 3, s[3], s[4]]);
        // The config is validated: `keypoint_stage` indexes a stage.
        let (head, tail) = self.encoder.split_at(self.keypoint_stage + 1);
        for conv in head {
            x = conv.forward(&x).gelu("tanh");
        }
        let fs = x.size();
        let features = x.view([b, self.cameras, fs[1], fs[2], fs[3]]);
        for conv in tail {
            x = conv.forward(&x).gelu("tanh");
        }
        let z = self.to_latent.forward(&x); // [B*cams, C, h, w]
        let latents = z
            .view([b, self.cameras, self.latent, self.grid_h * self.grid_w])
            .permute([0, 1, 3, 2])
            .reshape([b, self.cameras * self.grid_h * self.grid_w, self.latent]);
        Encoded { latents, features }
    }

    /// Latent tokens `[B, N, C]` → images `[B, cameras, 3, H, W]` in [-1, 1].
    pub fn decode(&self, latents: &Tensor) -> Tensor {
        let b = latents.size()[0];
        let mut x = latents
            .view([b, self.cameras, self.grid_h * self.grid_w, self.latent])
            .permute([0, 1, 3, 2])
            .reshape([b * self.cameras, self.latent, self.grid_h, self.grid_w]);
        x = self.from_latent.forward(&x);
        let last = self.decoder.len().saturating_sub(1);
        for (i, conv) in self.decoder.iter().enumerate() {
            x = conv.forward(&x);
            x = if i == last { x.tanh() } else { x.gelu("tanh") };
        }
        let s = x.size();
        x.view([b, self.cameras, 3, s[2], s[3]])
    }
}
