//! The `dkspose` commands, one module per group, and what they share.

use clap::Args;
use dkspose::{PredictorConfig, PrepConfig, VoteConfig};

pub(crate) mod data;
pub(crate) mod ffb6d;
pub(crate) mod learn;
pub(crate) mod models;

/// Overlays of small frames are enlarged to about 640 px wide; larger frames keep their
/// own resolution.
pub(crate) fn overlay_scale(rgb: &dks_geom::Rgb8) -> usize {
    (640 / rgb.width.max(1)).clamp(1, 4)
}

pub(crate) fn bar(n: usize, what: &str, quiet: bool) -> indicatif::ProgressBar {
    let b = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(n as u64)
    };
    b.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {{per_sec}} eta {{eta}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

/// The training data of `train` and `train-ffb6d`.
#[derive(Args, Debug, Clone)]
pub struct DataArgs {
    /// A dataset to train on, repeatable for a mix: `ROOT[:key=value,…]` with `split=`
    /// (BOP split, YCB-Video `data`/`data_syn`), `list=` (YCB-Video: a frame list
    /// relative to ROOT such as image_sets/train.txt or FFB6D's train_data_list.txt;
    /// LineMOD: `train` or `test`) and `weight=` (sources are drawn in proportion to
    /// their weights, default 1), e.g. `--dataset ycbv:list=image_sets/train.txt
    /// --dataset runs/synth:weight=3`. Layouts: BOP, YCB-Video native, LineMOD
    /// (DenseFusion/PVN3D/FFB6D preprocessed). Instances of objects outside --objects
    /// are background.
    #[arg(long = "dataset", required = true)]
    pub datasets: Vec<String>,
    /// Split of the datasets that name none (BOP default: train; other layouts:
    /// every frame of the list).
    #[arg(long)]
    pub split: Option<String>,
}

impl DataArgs {
    /// The sources, parsed and with their splits filled in.
    pub fn sources(&self) -> anyhow::Result<Vec<dkspose_app::data::DataSource>> {
        self.datasets
            .iter()
            .map(|d| {
                dkspose_app::data::DataSource::parse(d)?.with_default_split(self.split.as_deref())
            })
            .collect()
    }
}

/// The inference flags `eval` and `predict` share.
#[derive(Args, Debug)]
pub(crate) struct InferenceArgs {
    /// Several instances per class (up to this many).
    #[arg(long, default_value_t = 1)]
    pub(crate) max_instances: usize,
    /// FBP off, i.e. FFB6D's own inference: an FFB6D network runs its centre and
    /// keypoint heads on every point, not only on the predicted foreground (DKS-Net's
    /// FBP, the default), and voting applies FFB6D's centre-cluster filter (points
    /// whose centre vote lies within 0.8 · radius of another class's centre join that
    /// class). Only predicted-foreground points vote either way; the compact network
    /// runs its heads on every point in both cases.
    #[arg(long)]
    pub(crate) no_fbp: bool,
    /// A stress test, not FFB6D's or the paper's inference: every predicted-background
    /// point joins every class's voting set with its own offsets.
    #[arg(long)]
    pub(crate) background_votes: bool,
    /// Refine every pose by point-to-plane ICP against the frame's depth.
    #[arg(long)]
    pub(crate) icp: bool,
    /// Points sampled per frame (compact network; an FFB6D checkpoint brings its own).
    /// Default: the number the model was trained with (its run's train_config.json or
    /// its shipped manifest), else 1,024.
    #[arg(long)]
    pub(crate) points: Option<usize>,
    /// Where the network runs: cpu, cuda or cuda:N (the FFB6D network in a build with
    /// `--features cuda`; sampling, voting and fitting stay on the CPU).
    #[arg(long, default_value = "cpu")]
    pub(crate) device: dkspose::ComputeDevice,
}

/// The points per frame a compact model was trained with, from `train_config.json`
/// (a run directory) or `manifest.json` (a shipped model) beside the checkpoint.
fn trained_points(checkpoint: &std::path::Path) -> Option<usize> {
    let dir = checkpoint.parent()?;
    let read = |name: &str| -> Option<serde_json::Value> {
        serde_json::from_str(&std::fs::read_to_string(dir.join(name)).ok()?).ok()
    };
    let n =
        read("train_config.json").and_then(|v| v["prep"]["n_points"].as_u64()).or_else(|| {
            read("manifest.json").and_then(|v| v["train_config"]["prep"]["n_points"].as_u64())
        })?;
    usize::try_from(n).ok().filter(|&n| n > 0)
}

impl InferenceArgs {
    /// The predictor settings these flags give (for no particular checkpoint).
    pub(crate) fn predictor_config(&self) -> PredictorConfig {
        self.predictor_config_for(None)
    }

    /// The predictor settings these flags give for `checkpoint`, whose training
    /// point count is the default of `--points`.
    pub(crate) fn predictor_config_for(
        &self,
        checkpoint: Option<&std::path::Path>,
    ) -> PredictorConfig {
        let n_points = self.points.or_else(|| checkpoint.and_then(trained_points)).unwrap_or(1024);
        PredictorConfig {
            prep: PrepConfig { n_points, ..PrepConfig::tiny() },
            vote: VoteConfig {
                max_instances: self.max_instances.max(1),
                fbp: !self.background_votes,
                center_filter: self.no_fbp.then_some(0.8),
                ..VoteConfig::default()
            },
            refine: self.icp.then(Default::default),
            foreground_heads: !self.no_fbp,
            device: self.device,
            ..Default::default()
        }
    }
}
