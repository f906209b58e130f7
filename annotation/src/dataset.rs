//! The annotated dataset on disk: one JSON Lines file per episode.
//!
//! `DIR/manifest.json` lists the episodes and the settings they were made
//! with. `DIR/episodes/SPLIT-SEED.jsonl` holds one episode. Its first line
//! is the [`EpisodeHeader`]: seed, split, instruction, subtasks and whether
//! the expert succeeded. Every further line is a [`Record`], one per frame:
//! the scene (from which both cameras re-render exactly, at any
//! resolution), the state, the action taken, the pipeline's labels, and the
//! world's ground truth beside them. The last frame is the final scene and
//! has no action.

use std::io::{BufRead, Write};
use std::path::Path;

use adawam_world::expert::{demonstrate, Noise};
use adawam_world::scene::Scene;
use adawam_world::task::Split;
use adawam_world::{Phase, World};
use serde::{Deserialize, Serialize};

use crate::{annotate, Demonstration, FrameLabel, Settings, Verifier};

/// Version of this format.
pub const FORMAT_VERSION: u32 = 1;

/// The first line of an episode file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeHeader {
    /// The world's seed.
    pub seed: u64,
    /// The split.
    pub split: Split,
    /// The task instruction.
    pub instruction: String,
    /// Each subtask's instruction, in order.
    pub subtasks: Vec<String>,
    /// Whether the expert succeeded.
    pub success: bool,
    /// Frames that follow.
    pub frames: usize,
}

/// One frame of an episode file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The pipeline's labels.
    #[serde(flatten)]
    pub label: FrameLabel,
    /// The scene before the action.
    pub scene: Scene,
    /// The proprio state.
    pub state: Vec<f32>,
    /// The expert's action (`None` on the final frame).
    pub action: Option<[f32; 7]>,
    /// The world's ground truth, for scoring the labels.
    pub truth: Phase,
}

/// `DIR/manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The pipeline's settings.
    pub settings: Settings,
    /// The expert's noise.
    pub noise: Noise,
    /// Episode files, relative to the directory.
    pub episodes: Vec<String>,
}

/// Why a dataset cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A line that is not what the format says.
    #[error("{path}, line {line}: {message}")]
    Format {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Demonstrates, annotates and writes the episodes of `seeds` in `split`
/// into `dir` (adding to its manifest). Returns each episode's labels with
/// its ground truth, for [`crate::score`].
pub fn write(
    dir: &Path,
    split: Split,
    seeds: std::ops::Range<u64>,
    noise: Noise,
    verifier: &dyn Verifier,
    settings: &Settings,
) -> Result<Vec<crate::Labelled>, DatasetError> {
    let episodes = dir.join("episodes");
    std::fs::create_dir_all(&episodes).map_err(io(&episodes))?;
    let manifest_path = dir.join("manifest.json");
    let mut manifest = match std::fs::read(&manifest_path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| DatasetError::Format {
            path: manifest_path.display().to_string(),
            line: e.line(),
            message: e.to_string(),
        })?,
        Err(_) => Manifest {
            format_version: FORMAT_VERSION,
            settings: *settings,
            noise,
            episodes: Vec::new(),
        },
    };
    let mut out = Vec::new();
    for seed in seeds {
        let d = demonstrate(World::new(seed, split), noise);
        let demo = Demonstration::from_demo(&d);
        let labels = annotate(&demo, verifier, settings);
        let truth = d.phases();
        let name = format!("episodes/{}-{seed:06}.jsonl", split_name(split));
        let path = dir.join(&name);
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).map_err(io(&path))?);
        let header = EpisodeHeader {
            seed,
            split,
            instruction: d.start.instruction(),
            subtasks: (0..d.start.subtasks.len())
                .map(|i| d.start.subtask_text(i))
                .collect(),
            success: d.success,
            frames: labels.len(),
        };
        writeln!(f, "{}", json(&header)).map_err(io(&path))?;
        for (t, label) in labels.iter().enumerate() {
            let rec = Record {
                label: label.clone(),
                scene: demo.scenes[t].clone(),
                state: demo.states[t].clone(),
                action: d.frames.get(t).map(|fr| fr.action),
                truth: truth[t],
            };
            writeln!(f, "{}", json(&rec)).map_err(io(&path))?;
        }
        f.flush().map_err(io(&path))?;
        if !manifest.episodes.contains(&name) {
            manifest.episodes.push(name);
        }
        out.push((labels, truth));
    }
    let text = serde_json::to_string_pretty(&manifest).unwrap_or_default();
    std::fs::write(&manifest_path, text).map_err(io(&manifest_path))?;
    Ok(out)
}

fn split_name(split: Split) -> &'static str {
    match split {
        Split::Seen => "seen",
        Split::Unseen => "unseen",
    }
}

/// One JSON line (these types always serialise).
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// Reads one episode file.
pub fn read_episode(path: &Path) -> Result<(EpisodeHeader, Vec<Record>), DatasetError> {
    let f = std::fs::File::open(path).map_err(io(path))?;
    let bad = |line: usize, message: String| DatasetError::Format {
        path: path.display().to_string(),
        line,
        message,
    };
    let mut lines = std::io::BufReader::new(f).lines();
    let first = lines
        .next()
        .ok_or_else(|| bad(1, "empty file".into()))?
        .map_err(io(path))?;
    let header: EpisodeHeader = serde_json::from_str(&first).map_err(|e| bad(1, e.to_string()))?;
    let mut records = Vec::with_capacity(header.frames);
    for (i, l) in lines.enumerate() {
        let l = l.map_err(io(path))?;
        records.push(serde_json::from_str(&l).map_err(|e| bad(i + 2, e.to_string()))?);
    }
    if records.len() != header.frames {
        return Err(bad(
            records.len() + 1,
            format!(
                "{} frames, the header says {}",
                records.len(),
                header.frames
            ),
        ));
    }
    Ok((header, records))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RenderVerifier;

    #[test]
    fn a_written_dataset_reads_back_and_re_renders_its_frames() {
        let dir = std::env::temp_dir().join(format!("adawam-dataset-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let s = Settings::default();
        let v = RenderVerifier { size: 64 };
        write(&dir, Split::Seen, 0..3, Noise::default(), &v, &s).unwrap();
        write(&dir, Split::Unseen, 0..2, Noise::default(), &v, &s).unwrap();
        let m: Manifest =
            serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(m.episodes.len(), 5);
        let (h, recs) = read_episode(&dir.join(&m.episodes[0])).unwrap();
        assert!(h.success && h.frames == recs.len() && h.subtasks.len() >= 2);
        assert!(recs.last().is_some_and(|r| r.action.is_none()));
        assert!(recs[..recs.len() - 1].iter().all(|r| r.action.is_some()));
        // The stored scene re-renders the frame exactly as the world did.
        let world = World::new(h.seed, h.split);
        let mut w0 = world.clone();
        w0.scene = recs[0].scene.clone();
        assert_eq!(w0.observe(64), world.observe(64));
        assert_eq!(recs[0].state, world.scene.state());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
