//! Loss curves: every logged point of a run as `loss.csv`, and `loss.png`
//! drawn from it (stage-1 terms and the stage-2 NLL, train and validation).

use std::path::Path;

use adawam_plot::{line_chart, Corner, LineChart, Series};

use crate::TrainError;

/// One logged point. Train rows are means over the steps since the last one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Row {
    /// 1 or 2.
    pub stage: u8,
    /// Optimizer step within the stage (1-based).
    pub step: usize,
    /// `train` or `val`.
    pub split: String,
    /// Learning rate.
    pub lr: f64,
    /// The stage's total loss.
    pub loss: f64,
    /// VideoDiT flow matching (stage 1).
    pub video_fm: f64,
    /// ActionDiT flow matching (stage 1).
    pub action_fm: f64,
    /// Router BCE `<TR>` (stage 1).
    pub router_text: f64,
    /// Router BCE `<VR>` (stage 1).
    pub router_visual: f64,
    /// Reconstruction (stage 1).
    pub reconstruction: f64,
    /// Text-reasoner NLL (stage 2).
    pub nll: f64,
    /// `<TR>` accuracy (stage-1 validation).
    pub text_accuracy: f64,
    /// `<VR>` accuracy (stage-1 validation).
    pub visual_accuracy: f64,
    /// Subtask exact match (stage-2 validation).
    pub subtask_accuracy: f64,
}

impl Row {
    /// Adds the loss terms of `o` (for averaging).
    pub fn add(&mut self, o: &Row) {
        self.loss += o.loss;
        self.video_fm += o.video_fm;
        self.action_fm += o.action_fm;
        self.router_text += o.router_text;
        self.router_visual += o.router_visual;
        self.reconstruction += o.reconstruction;
        self.nll += o.nll;
    }

    /// The mean of `n` added rows, labelled.
    pub fn mean(&self, n: usize, stage: u8, step: usize, split: &str, lr: f64) -> Row {
        let k = n.max(1) as f64;
        Row {
            stage,
            step,
            split: split.into(),
            lr,
            loss: self.loss / k,
            video_fm: self.video_fm / k,
            action_fm: self.action_fm / k,
            router_text: self.router_text / k,
            router_visual: self.router_visual / k,
            reconstruction: self.reconstruction / k,
            nll: self.nll / k,
            ..Row::default()
        }
    }
}

/// The points of a run.
#[derive(Debug, Clone, Default)]
pub struct LossLog {
    rows: Vec<Row>,
}

/// Reads one loss term of a row.
type Field = fn(&Row) -> f64;

/// The CSV header of `loss.csv`.
pub const HEADER: &str = "stage,step,split,lr,loss,video_fm,action_fm,router_text,router_visual,reconstruction,nll,text_accuracy,visual_accuracy,subtask_accuracy";

impl LossLog {
    /// Appends a point.
    pub fn push(&mut self, r: Row) {
        self.rows.push(r);
    }

    /// The points so far.
    pub fn last_step(&self, stage: u8) -> Option<usize> {
        self.rows
            .iter()
            .filter(|r| r.stage == stage)
            .map(|r| r.step)
            .max()
    }

    /// Every point, in order.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }

    /// The CSV text.
    pub fn csv(&self) -> String {
        let mut s = String::from(HEADER);
        s.push('\n');
        for r in &self.rows {
            s.push_str(&format!(
                "{},{},{},{:.6e},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4}\n",
                r.stage,
                r.step,
                r.split,
                r.lr,
                r.loss,
                r.video_fm,
                r.action_fm,
                r.router_text,
                r.router_visual,
                r.reconstruction,
                r.nll,
                r.text_accuracy,
                r.visual_accuracy,
                r.subtask_accuracy
            ));
        }
        s
    }

    /// Writes `loss.csv` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), TrainError> {
        let p = dir.join("loss.csv");
        std::fs::write(&p, self.csv()).map_err(|source| TrainError::Io { path: p, source })
    }

    fn series(&self, stage: u8, split: &str, name: &str, f: Field) -> Series {
        Series {
            name: name.into(),
            points: self
                .rows
                .iter()
                .filter(|r| r.stage == stage && r.split == split)
                .map(|r| (r.step as f64, f(r)))
                .collect(),
        }
    }

    /// Whether any point of `stage` was logged.
    fn has(&self, stage: u8) -> bool {
        self.rows.iter().any(|r| r.stage == stage)
    }

    /// A train and a validation series of `stage` for each field, named
    /// `"{name} ({train})"` and `"{name} ({val})"`.
    fn train_and_val(
        &self,
        stage: u8,
        fields: &[(&str, Field)],
        train: &str,
        val: &str,
    ) -> Vec<Series> {
        let mut series = Vec::new();
        for &(name, f) in fields {
            series.push(self.series(stage, "train", &format!("{name} ({train})"), f));
            series.push(self.series(stage, "val", &format!("{name} ({val})"), f));
        }
        series
    }

    /// Draws `loss.png` (stage 1), `loss-stage2.png` and, after DAgger
    /// rounds, `loss-dagger.png` (after `--action-prefix` rounds,
    /// `loss-action-prefix.png`) into `dir`.
    pub fn plot(&self, dir: &Path) -> Result<(), TrainError> {
        let s1: [(&str, Field); 5] = [
            ("VideoDiT FM", |r| r.video_fm),
            ("ActionDiT FM", |r| r.action_fm),
            ("router BCE <TR>", |r| r.router_text),
            ("router BCE <VR>", |r| r.router_visual),
            ("reconstruction", |r| r.reconstruction),
        ];
        // A run resumed after stage 1 logs no stage-1 point.
        if self.has(1) {
            let series = self.train_and_val(1, &s1, "train", "val");
            line_chart(
                &dir.join("loss.png"),
                &LineChart {
                    title: "Stage 1: L_FM + λ Σ L_BCE (+ reconstruction)".into(),
                    x_label: "optimizer step".into(),
                    y_label: "loss".into(),
                    log_y: true,
                    series,
                    legend: Corner::UpperRight,
                },
            )?;
        }
        // A --refit-visual run logs no stage-2 point.
        if self.has(2) {
            line_chart(
                &dir.join("loss-stage2.png"),
                &LineChart {
                    title: "Stage 2: text reasoner NLL (backbone frozen)".into(),
                    x_label: "optimizer step".into(),
                    y_label: "NLL".into(),
                    log_y: true,
                    series: vec![
                        self.series(2, "train", "NLL (train)", |r| r.nll),
                        self.series(2, "val", "NLL (val)", |r| r.nll),
                    ],
                    legend: Corner::UpperRight,
                },
            )?;
        }
        if self.has(3) {
            let fm: [(&str, Field); 2] = [
                ("VideoDiT FM", |r| r.video_fm),
                ("ActionDiT FM", |r| r.action_fm),
            ];
            let series = self.train_and_val(3, &fm, "train: demos and aggregate", "val: demos");
            line_chart(
                &dir.join("loss-dagger.png"),
                &LineChart {
                    title:
                        "DAgger rounds: fine-tuning on demonstrations and expert-labelled rollouts"
                            .into(),
                    x_label: "optimizer step (all rounds)".into(),
                    y_label: "loss".into(),
                    log_y: true,
                    series,
                    legend: Corner::UpperRight,
                },
            )?;
        }
        if self.has(5) {
            let fm: [(&str, Field); 1] = [("ActionDiT FM", |r| r.action_fm)];
            let series = self.train_and_val(
                5,
                &fm,
                "train: demos and rollouts, some with a prefix",
                "val: demos, some with a prefix",
            );
            line_chart(
                &dir.join("loss-action-prefix.png"),
                &LineChart {
                    title: "--action-prefix: the ActionDiT given the actions executed meanwhile"
                        .into(),
                    x_label: "optimizer step (all rounds)".into(),
                    y_label: "loss".into(),
                    log_y: true,
                    series,
                    legend: Corner::UpperRight,
                },
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_has_one_line_per_point_and_the_header() {
        let mut l = LossLog::default();
        let mut a = Row::default();
        a.add(&Row {
            loss: 2.0,
            video_fm: 1.0,
            ..Row::default()
        });
        a.add(&Row {
            loss: 4.0,
            video_fm: 3.0,
            ..Row::default()
        });
        l.push(a.mean(2, 1, 10, "train", 1e-3));
        let csv = l.csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], HEADER);
        assert!(
            lines[1].starts_with("1,10,train,1.000000e-3,3.000000,2.000000,"),
            "{}",
            lines[1]
        );
        assert_eq!(lines.len(), 2);
    }
}
