//! What the simulated robots send: the mode mix over sessions, and
//! deterministic observations of a chosen size and encoding.

use adawam_client::{Image, Observation};
use anyhow::{bail, Context};

/// One entry of the mode mix: `MODE@WEIGHT`.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeShare {
    /// A server reasoning mode (`adaptive`, `action_only`, `forced:tr=0,vr=1`, …).
    pub mode: String,
    /// Relative weight.
    pub weight: f64,
}

/// Parses `MODE@WEIGHT` or a bare `MODE` (weight 1). (`@`, because forced
/// modes themselves contain `=`.)
pub fn parse_share(s: &str) -> anyhow::Result<ModeShare> {
    let (mode, weight) = match s.rsplit_once('@') {
        Some((mode, w)) => {
            let weight: f64 = w
                .parse()
                .map_err(|_| anyhow::anyhow!("--mode {s}: `{w}` is not a number"))?;
            if !(weight > 0.0 && weight.is_finite()) {
                bail!("--mode {s}: the weight must be a positive number");
            }
            (mode, weight)
        }
        None => (s, 1.0),
    };
    if mode.is_empty() {
        bail!("--mode {s}: no mode");
    }
    Ok(ModeShare {
        mode: mode.to_string(),
        weight,
    })
}

/// The mode of each of `n` sessions: session `i` takes the mode whose
/// cumulative share covers `(i + 0.5) / n`, so the counts follow the weights
/// as closely as `n` allows, the same way on every run.
pub fn assign_modes(shares: &[ModeShare], n: usize) -> Vec<usize> {
    let total: f64 = shares.iter().map(|s| s.weight).sum();
    (0..n)
        .map(|i| {
            let x = (i as f64 + 0.5) / n as f64 * total;
            let mut acc = 0.0;
            for (j, s) in shares.iter().enumerate() {
                acc += s.weight;
                if x < acc {
                    return j;
                }
            }
            shares.len() - 1
        })
        .collect()
}

/// What a `--mode` mix divides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MixBy {
    /// Each robot (session) has one mode; the weights divide the robots.
    Session,
    /// Each robot has a session of every mode; the weights divide its requests.
    Request,
}

/// Smooth weighted round robin: which of the weighted entries the next
/// request goes to. Over any `n` picks each entry's count is within one of
/// `n × weight / total`, and the picks are spread out, not in runs.
#[derive(Debug, Clone)]
pub struct Schedule {
    weights: Vec<f64>,
    current: Vec<f64>,
}

impl Schedule {
    /// A schedule over `weights` (positive), advanced by `skip` picks.
    pub fn new(weights: &[f64], skip: usize) -> Self {
        let mut s = Schedule {
            weights: weights.to_vec(),
            current: vec![0.0; weights.len()],
        };
        for _ in 0..skip {
            s.next();
        }
        s
    }

    /// The index of the next pick.
    pub fn next(&mut self) -> usize {
        let total: f64 = self.weights.iter().sum();
        for (c, w) in self.current.iter_mut().zip(&self.weights) {
            *c += w;
        }
        let mut best = 0;
        for (j, c) in self.current.iter().enumerate() {
            if *c > self.current[best] {
                best = j;
            }
        }
        self.current[best] -= total;
        best
    }
}

/// How images travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Encoding {
    /// Raw HxWx3 bytes.
    Raw,
    /// PNG files (the server decodes them).
    Png,
}

/// A deterministic RGB frame of `size`², varied by `seed` and `t`.
pub fn frame(size: usize, seed: u64, t: u64) -> Vec<u8> {
    let mut data = Vec::with_capacity(size * size * 3);
    for r in 0..size {
        for c in 0..size {
            let v = (r * 3 + c * 5 + seed as usize * 41 + t as usize * 7) % 256;
            data.extend_from_slice(&[v as u8, ((v * 3) % 256) as u8, ((r + c) % 256) as u8]);
        }
    }
    data
}

/// The observation session `seed` sends at step `t`, for the given cameras.
pub fn observation(
    cameras: &[String],
    state_dim: usize,
    size: usize,
    encoding: Encoding,
    seed: u64,
    t: u64,
) -> anyhow::Result<Observation> {
    let mut images = Vec::with_capacity(cameras.len());
    for (k, cam) in cameras.iter().enumerate() {
        let data = frame(size, seed + k as u64 * 1000, t);
        let img = match encoding {
            Encoding::Raw => Image::Raw {
                height: size,
                width: size,
                channels: 3,
                data,
            },
            Encoding::Png => {
                let buf = image::RgbImage::from_raw(size as u32, size as u32, data)
                    .context("building a frame")?;
                let mut png = Vec::new();
                buf.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                    .context("encoding a PNG frame")?;
                Image::Encoded(png)
            }
        };
        images.push((cam.clone(), img));
    }
    Ok(Observation {
        images,
        state: (0..state_dim)
            .map(|d| ((d as f32) * 0.1 + t as f32 * 0.01).sin())
            .collect(),
        client_timestamp: None,
        prefix: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_request_schedule_follows_the_weights_and_spreads_the_picks() {
        let mut s = Schedule::new(&[36.0, 4.0], 0);
        let picks: Vec<usize> = (0..400).map(|_| s.next()).collect();
        assert_eq!(picks.iter().filter(|&&j| j == 1).count(), 40);
        // Spread: never two light picks in a row, and every window of 10 has one.
        assert!(picks.windows(2).all(|w| w != [1, 1]));
        assert!(picks.windows(10).all(|w| w.contains(&1)), "{picks:?}");
        let mut q = Schedule::new(&[3.0, 1.0], 0);
        let first: Vec<usize> = (0..8).map(|_| q.next()).collect();
        assert_eq!(first.iter().filter(|&&j| j == 1).count(), 2);
        // A skipped schedule is the same sequence, later.
        let mut r = Schedule::new(&[3.0, 1.0], 3);
        let later: Vec<usize> = (0..5).map(|_| r.next()).collect();
        assert_eq!(later, first[3..8]);
    }

    #[test]
    fn shares_parse_and_assign_in_proportion() {
        let s = vec![
            parse_share("action_only@3").unwrap(),
            parse_share("forced:tr=0,vr=1@1").unwrap(),
        ];
        assert_eq!(s[1].mode, "forced:tr=0,vr=1");
        let bare = parse_share("forced:tr=0,vr=1").unwrap();
        assert_eq!((bare.mode.as_str(), bare.weight), ("forced:tr=0,vr=1", 1.0));
        assert!(parse_share("adaptive@-1").is_err());
        assert!(parse_share("adaptive@x").is_err());
        let a = assign_modes(&s, 16);
        assert_eq!(a.iter().filter(|&&j| j == 1).count(), 4);
        assert_eq!(assign_modes(&s, 16), a, "deterministic");
        let one = assign_modes(&s[..1], 3);
        assert_eq!(one, vec![0, 0, 0]);
    }

    #[test]
    fn observations_are_deterministic_and_sized() {
        let cams = vec!["front".to_string(), "wrist".to_string()];
        let a = observation(&cams, 8, 32, Encoding::Raw, 1, 2).unwrap();
        assert_eq!(a, observation(&cams, 8, 32, Encoding::Raw, 1, 2).unwrap());
        assert_ne!(a, observation(&cams, 8, 32, Encoding::Raw, 1, 3).unwrap());
        match &a.images[0].1 {
            Image::Raw { data, .. } => assert_eq!(data.len(), 32 * 32 * 3),
            other => panic!("{other:?}"),
        }
        let p = observation(&cams, 8, 32, Encoding::Png, 1, 2).unwrap();
        assert!(matches!(&p.images[0].1, Image::Encoded(b) if b.starts_with(b"\x89PNG")));
    }
}
