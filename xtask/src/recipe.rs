//! The paper's training recipes as `dkspose train-ffb6d` commands
//! (`cargo xtask train --recipe ycbv|linemod`), from FFB6D's training setup as
//! ../shared/docs/ffb6d-reference.md records it: the full network (33.8 M
//! parameters, 480×640, 12,800 points), Adam with CyclicLR 1e-5…1e-3, FFB6D's
//! augmentation with real backgrounds pasted into synthetic frames, real : synthetic
//! drawn 0.2 : 0.8 (YCB-Video) or 0.3 : 0.7 (LineMOD: renders 60 %, fused 40 % of the
//! synthetic draws), DKS weights (the paper), the
//! ResNet34 initialised from ImageNet. FFB6D ran 25 "epochs" of len(list)/3
//! iterations at batch 3 on each of 8 GPUs: one step here is that iteration, batch 24
//! in one process, or split over `--gpus N` data-parallel processes
//! (`scripts/train-multi-gpu.sh`, a CUDA + NCCL build). `--scale cpu` is the same
//! recipe at the `ffb6d-tiny` size and 1/400 of the steps: a check that it runs, not
//! the paper's result.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

/// `cargo xtask train --recipe …` options.
#[derive(Args, Debug, Clone)]
pub struct RecipeArgs {
    /// `ycbv` (one network, 21 objects, real + data_syn) or `linemod` (one network
    /// per object: run once per object with an objects directory of that object).
    #[arg(long)]
    pub recipe: String,
    /// Dataset root: YCB-Video native, or LineMOD preprocessed (DenseFusion's).
    #[arg(long)]
    pub root: PathBuf,
    /// Objects directory (`dkspose objects`; YCB-Video: its 21 classes with the
    /// class ids of classes.txt; LineMOD: the one object).
    #[arg(long)]
    pub objects: PathBuf,
    /// Run directory.
    #[arg(long)]
    pub out: PathBuf,
    /// torchvision's ImageNet ResNet34 (`resnet34-b627a593.pth`); required at full
    /// scale, as in the paper.
    #[arg(long)]
    pub backbone: Option<PathBuf>,
    /// YCB-Video: the real training frames, a list relative to the root (FFB6D used
    /// every 7th frame of the training videos; YCB-Video ships image_sets/train.txt).
    #[arg(long, default_value = "image_sets/train.txt")]
    pub real_list: String,
    /// Frames in the real list, for the step count (FFB6D: 16,189 real + 80,000
    /// data_syn = 96,189; LineMOD: the object's train.txt plus its renders).
    #[arg(long)]
    pub frames: Option<u64>,
    /// LineMOD: synthetic datasets of the object (e.g. `dkspose synth` output)
    /// instead of FFB6D's `renders/` and `fuse/` beside `data/`, repeatable.
    #[arg(long)]
    pub synthetic: Vec<PathBuf>,
    /// `full` (the paper's size, for GPUs) or `cpu`.
    #[arg(long, default_value = "full")]
    pub scale: String,
    /// Train on this many GPUs of this machine, one data-parallel process each
    /// (`scripts/train-multi-gpu.sh`; a `--features nccl` build): the batch is split
    /// between them. 0: one process on the CPU.
    #[arg(long, default_value_t = 0)]
    pub gpus: usize,
    /// Print the command instead of running it.
    #[arg(long)]
    pub dry_run: bool,
}

/// The `dkspose` arguments of a recipe.
pub fn command(a: &RecipeArgs) -> Result<Vec<String>> {
    let root = a.root.to_string_lossy().into_owned();
    let cpu = match a.scale.as_str() {
        "full" => false,
        "cpu" => true,
        s => bail!("--scale {s}: full or cpu"),
    };
    let mut v: Vec<String> = vec!["train-ffb6d".into()];
    let (default_frames, per_epoch_divisor) = match a.recipe.as_str() {
        "ycbv" => {
            v.extend([
                "--dataset".into(),
                format!("{root}:split=data,list={},weight=0.2", a.real_list),
                "--dataset".into(),
                format!("{root}:split=data_syn,synthetic=1,weight=0.8"),
            ]);
            (96_189u64, 3u64)
        }
        "linemod" => {
            v.extend(["--dataset".into(), format!("{root}:split=data,list=train,weight=0.3")]);
            if a.synthetic.is_empty() {
                // FFB6D's renders/ and fuse/ beside data/: synthetic draws 60 % / 40 %.
                v.extend([
                    "--dataset".into(),
                    format!("{root}:split=renders,synthetic=1,weight=0.42"),
                    "--dataset".into(),
                    format!("{root}:split=fuse,synthetic=1,weight=0.28"),
                ]);
            } else {
                let w = 0.7 / a.synthetic.len() as f64;
                for s in &a.synthetic {
                    v.extend([
                        "--dataset".into(),
                        format!("{}:synthetic=1,weight={w}", s.to_string_lossy()),
                    ]);
                }
            }
            (10_000u64, 3u64)
        }
        r => bail!("--recipe {r}: ycbv or linemod"),
    };
    let frames = a.frames.unwrap_or(default_frames);
    // 25 epochs of len/3 iterations; one step here = the 8 GPUs' iteration.
    let full_steps = 25 * frames / per_epoch_divisor;
    let (preset, steps, batch) = if cpu {
        ("ffb6d-tiny", (full_steps / 400).max(100), 3)
    } else {
        ("paper", full_steps, 24)
    };
    // the global batch split over the GPUs (FFB6D: 3 on each of 8)
    let batch = match a.gpus {
        0 => batch,
        g if batch % g == 0 => batch / g,
        g => bail!("--gpus {g}: the recipe's batch of {batch} must split evenly over the GPUs"),
    };
    v.extend([
        "--objects".into(),
        a.objects.to_string_lossy().into_owned(),
        "--out".into(),
        a.out.to_string_lossy().into_owned(),
        "--preset".into(),
        preset.into(),
        "--steps".into(),
        steps.to_string(),
        "--batch".into(),
        batch.to_string(),
        "--augment-ffb6d".into(),
        "--val-every".into(),
        (steps / 50).max(1).to_string(),
        "--resume".into(),
    ]);
    match (&a.backbone, cpu) {
        (Some(b), false) => v.extend(["--init-backbone".into(), b.to_string_lossy().into_owned()]),
        (None, false) => bail!(
            "--recipe {} at full scale needs --backbone resnet34-b627a593.pth (torchvision's \
             ImageNet ResNet34; see README)",
            a.recipe
        ),
        // The ImageNet weights need full CNN widths; ffb6d-tiny has narrow ones.
        (_, true) => {}
    }
    Ok(v)
}

/// The program and arguments that run a recipe: `dkspose` itself, or the multi-GPU
/// launcher with the GPU count first.
pub fn launch(a: &RecipeArgs) -> Result<(Option<String>, Vec<String>)> {
    let cmd = command(a)?;
    Ok(if a.gpus == 0 {
        (None, cmd)
    } else {
        // the launcher adds --device, --world-size, --rank and --dist-init per process
        let flags = cmd.into_iter().skip(1);
        (
            Some("scripts/train-multi-gpu.sh".into()),
            std::iter::once(a.gpus.to_string()).chain(flags).collect(),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(recipe: &str, scale: &str) -> RecipeArgs {
        RecipeArgs {
            recipe: recipe.into(),
            root: "YCB".into(),
            objects: "obj".into(),
            out: "run".into(),
            backbone: Some("r34.pth".into()),
            real_list: "image_sets/train.txt".into(),
            frames: None,
            synthetic: vec!["syn".into()],
            scale: scale.into(),
            gpus: 0,
            dry_run: true,
        }
    }

    #[test]
    fn recipes_build_the_paper_commands() {
        let c = command(&args("ycbv", "full")).unwrap_or_else(|e| panic!("{e}"));
        let s = c.join(" ");
        assert!(s.contains("YCB:split=data,list=image_sets/train.txt,weight=0.2"), "{s}");
        assert!(s.contains("YCB:split=data_syn,synthetic=1,weight=0.8"), "{s}");
        assert!(s.contains("--preset paper --steps 801575 --batch 24"), "{s}");
        assert!(s.contains("--init-backbone r34.pth"), "{s}");
        let c = command(&args("ycbv", "cpu")).unwrap_or_else(|e| panic!("{e}")).join(" ");
        assert!(
            c.contains("--preset ffb6d-tiny --steps 2003 --batch 3") && !c.contains("r34"),
            "{c}"
        );
        let c = command(&args("linemod", "full")).unwrap_or_else(|e| panic!("{e}")).join(" ");
        assert!(c.contains("YCB:split=data,list=train,weight=0.3"), "{c}");
        assert!(c.contains("syn:synthetic=1,weight=0.7"), "{c}");
        let own = RecipeArgs { synthetic: vec![], ..args("linemod", "cpu") };
        let c = command(&own).unwrap_or_else(|e| panic!("{e}")).join(" ");
        assert!(c.contains("YCB:split=renders,synthetic=1,weight=0.42"), "{c}");
        assert!(c.contains("YCB:split=fuse,synthetic=1,weight=0.28"), "{c}");
        let no_bb = RecipeArgs { backbone: None, ..args("ycbv", "full") };
        assert!(command(&no_bb).is_err());
        assert!(command(&args("tless", "full")).is_err());
        // 8 GPUs: FFB6D's batch of 3 on each, through the launcher
        let (prog, l) = launch(&RecipeArgs { gpus: 8, ..args("ycbv", "full") })
            .unwrap_or_else(|e| panic!("{e}"));
        let l = l.join(" ");
        assert_eq!(prog.as_deref(), Some("scripts/train-multi-gpu.sh"));
        assert!(l.starts_with("8 --dataset") && l.contains("--steps 801575 --batch 3"), "{l}");
        assert!(command(&RecipeArgs { gpus: 5, ..args("ycbv", "full") }).is_err());
    }
}
