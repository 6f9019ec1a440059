//! Training data: the frames of one or more datasets in any layout rgbd-io reads
//! (BOP, YCB-Video native, LineMOD as preprocessed by DenseFusion/PVN3D/FFB6D), each
//! with a sampling weight, and the order a run draws them in: a pure function of the
//! seed and the sample number, so a resumed run continues the order exactly.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rgbd_io::dataset::{detect_layout, Layout};
use rgbd_io::{Frame, FrameId, RgbdDataset};
use serde::{Deserialize, Serialize};

use dkspose::objects::ObjectSet;

/// One dataset a run trains on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataSource {
    /// Dataset root (its layout is detected).
    pub root: PathBuf,
    /// Only the frames of this split ([`FrameId::split`]: a BOP split such as `train`
    /// or `train_pbr`, YCB-Video `data` or `data_syn`, LineMOD `data`); `None`: every
    /// frame (of the list). A BOP dataset needs one.
    #[serde(default)]
    pub split: Option<String>,
    /// YCB-Video: a frame list relative to the root (`image_sets/train.txt`, FFB6D's
    /// `train_data_list.txt`, which mixes `data/…` and `data_syn/…`); LineMOD: `train`
    /// or `test` (every object's `train.txt` / `test.txt`). `None`: every frame.
    #[serde(default)]
    pub list: Option<String>,
    /// Rendered frames (FFB6D's `data_syn`, `dkspose synth` output): with FFB6D's
    /// treatment (`--augment ffb6d`) they get its synthetic-frame augmentation and
    /// the background of a random frame of the sources that are not synthetic.
    #[serde(default)]
    pub synthetic: bool,
    /// Relative sampling weight (> 0): sources are drawn in proportion to it,
    /// whatever their sizes (FFB6D's YCB-Video recipe draws real and `data_syn`
    /// frames about 1 : 3 this way).
    #[serde(default = "one")]
    pub weight: f64,
}

fn one() -> f64 {
    1.0
}

impl DataSource {
    /// A BOP split with weight 1.
    pub fn bop(root: &Path, split: &str) -> Self {
        DataSource {
            root: root.to_path_buf(),
            split: Some(split.into()),
            list: None,
            synthetic: false,
            weight: 1.0,
        }
    }

    /// Parses `ROOT[:key=value,…]` with keys `split`, `list`, `synthetic`, `weight`, e.g.
    /// `ycbv:list=image_sets/train.txt,weight=1` (a root containing `:` cannot take
    /// options; without options the whole string is the root).
    pub fn parse(s: &str) -> Result<Self> {
        let (root, opts) = match s.rsplit_once(':') {
            Some((r, o)) if o.contains('=') => (r, Some(o)),
            _ => (s, None),
        };
        let mut d = DataSource {
            root: root.into(),
            split: None,
            list: None,
            synthetic: false,
            weight: 1.0,
        };
        for kv in opts.into_iter().flat_map(|o| o.split(',')) {
            let Some((k, v)) = kv.split_once('=') else {
                bail!("--dataset {s}: '{kv}' is not key=value (split, list, synthetic, weight)");
            };
            match k {
                "split" => d.split = Some(v.into()),
                "list" => d.list = Some(v.into()),
                "synthetic" => {
                    d.synthetic = match v {
                        "1" | "true" | "yes" => true,
                        "0" | "false" | "no" => false,
                        _ => bail!("--dataset {s}: synthetic={v} is not 1 or 0"),
                    }
                }
                "weight" => {
                    d.weight = v
                        .parse()
                        .ok()
                        .filter(|w: &f64| w.is_finite() && *w > 0.0)
                        .with_context(|| format!("--dataset {s}: weight '{v}' is not > 0"))?
                }
                _ => bail!("--dataset {s}: unknown option '{k}' (split, list, synthetic, weight)"),
            }
        }
        Ok(d)
    }

    /// Opens the dataset with its list; errors name the root and what is wrong.
    pub fn open(&self) -> Result<Box<dyn RgbdDataset + Send + Sync>> {
        let root = &self.root;
        let layout =
            detect_layout(root).with_context(|| format!("opening dataset {}", root.display()))?;
        Ok(match (layout, &self.list) {
            (Layout::Bop, Some(_)) => bail!(
                "{}: a BOP dataset has no frame lists; choose frames with split=…",
                root.display()
            ),
            (Layout::Bop, None) => {
                if self.split.is_none() {
                    bail!(
                        "{}: a BOP dataset needs a split (e.g. train, train_pbr)",
                        root.display()
                    );
                }
                Box::new(rgbd_io::BopDataset::open(root)?)
            }
            (Layout::Ycb, list) => {
                let ds = rgbd_io::YcbDataset::open(root)?;
                Box::new(match list {
                    Some(l) => ds
                        .with_list(l)
                        .with_context(|| format!("{}: frame list {l}", root.display()))?,
                    None => ds,
                })
            }
            (Layout::Linemod, list) => {
                let ds = rgbd_io::linemod::LinemodDataset::open(root)?;
                Box::new(match list.as_deref() {
                    Some(l @ ("train" | "test")) => ds.with_split(l),
                    Some(l) => bail!(
                        "{}: a LineMOD list is `train` or `test` (each object's train.txt / \
                         test.txt), not '{l}'",
                        root.display()
                    ),
                    None => ds,
                })
            }
        })
    }

    /// This source with `split` filled in when it names none: `default` for a BOP
    /// dataset (`train` when `default` is `None`), `default` (possibly none: every
    /// frame) for the other layouts.
    pub fn with_default_split(mut self, default: Option<&str>) -> Result<Self> {
        if self.split.is_none() {
            let layout = detect_layout(&self.root)
                .with_context(|| format!("opening dataset {}", self.root.display()))?;
            self.split = match layout {
                Layout::Bop => Some(default.unwrap_or("train").into()),
                _ => default.map(String::from),
            };
        }
        Ok(self)
    }

    /// A short description for messages, e.g. `ycbv (data, list image_sets/train.txt)`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        parts.extend(self.split.as_ref().map(|s| format!("split {s}")));
        parts.extend(self.list.as_ref().map(|l| format!("list {l}")));
        if self.synthetic {
            parts.push("synthetic".into());
        }
        if self.weight != 1.0 {
            parts.push(format!("weight {}", self.weight));
        }
        if parts.is_empty() {
            self.root.display().to_string()
        } else {
            format!("{} ({})", self.root.display(), parts.join(", "))
        }
    }
}

type Dataset = Box<dyn RgbdDataset + Send + Sync>;
/// A per-frame transform applied when a frame is loaded (e.g. resizing to the
/// network's input size).
pub type FrameMap = Box<dyn Fn(Frame) -> Frame + Send + Sync>;

enum Store {
    /// Every frame, read once.
    Memory(Vec<Frame>),
    /// Frames read from disk when drawn: `(dataset, frame id)` per frame.
    Disk { datasets: Vec<Dataset>, ids: Vec<(usize, FrameId)>, map: Option<FrameMap> },
}

/// The frames of a run's sources: in memory, or (for datasets too large for memory)
/// read from disk each time one is drawn. Frame `i` of the run is the same frame
/// either way; [`TrainFrames::frame`] drops the instances of objects outside the set
/// (and those without a visible mask) in both.
pub struct TrainFrames {
    store: Store,
    /// Object ids of the set.
    keep: Vec<u32>,
    /// Per source: the range of its frames.
    pub ranges: Vec<std::ops::Range<usize>>,
    /// Ground-truth instances dropped when the frames were read into memory: objects
    /// outside the object set, and instances without a visible mask (their points are
    /// background to the network). 0 when streaming (counted as frames are read).
    pub dropped_instances: usize,
}

impl std::fmt::Debug for TrainFrames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainFrames")
            .field("frames", &self.len())
            .field("streaming", &self.is_streaming())
            .field("ranges", &self.ranges)
            .finish_non_exhaustive()
    }
}

fn keep_known(f: &mut Frame, keep: &[u32]) -> usize {
    let before = f.gt.len();
    // LineMOD's folder 02 lists the other objects of its frames without masks:
    // without a visible mask an instance cannot label points, so it goes too.
    f.gt.retain(|g| keep.contains(&g.obj_id) && g.mask_visib.is_some());
    before - f.gt.len()
}

impl TrainFrames {
    /// Number of frames.
    pub fn len(&self) -> usize {
        match &self.store {
            Store::Memory(f) => f.len(),
            Store::Disk { ids, .. } => ids.len(),
        }
    }

    /// Whether there is no frame.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether frames are read from disk when drawn.
    pub fn is_streaming(&self) -> bool {
        matches!(self.store, Store::Disk { .. })
    }

    /// Frame `i`: borrowed from memory, or read (and mapped) from disk.
    pub fn frame(&self, i: usize) -> Result<std::borrow::Cow<'_, Frame>> {
        match &self.store {
            Store::Memory(f) => f
                .get(i)
                .map(std::borrow::Cow::Borrowed)
                .with_context(|| format!("frame {i} of {}", f.len())),
            Store::Disk { datasets, ids, map } => {
                let (d, id) = ids.get(i).with_context(|| format!("frame {i} of {}", ids.len()))?;
                let mut f = datasets[*d]
                    .load_frame(id)
                    .with_context(|| format!("loading training frame {id}"))?;
                keep_known(&mut f, &self.keep);
                Ok(std::borrow::Cow::Owned(match map {
                    Some(m) => m(f),
                    None => f,
                }))
            }
        }
    }

    /// Applies `map` to every frame: now in memory, on each read when streaming.
    pub fn map_frames(self, map: FrameMap) -> Self {
        let store = match self.store {
            Store::Memory(f) => Store::Memory(f.into_par_iter().map(&map).collect()),
            Store::Disk { datasets, ids, map: old } => {
                let map: FrameMap = match old {
                    Some(o) => Box::new(move |f| map(o(f))),
                    None => map,
                };
                Store::Disk { datasets, ids, map: Some(map) }
            }
        };
        TrainFrames { store, ..self }
    }
}

/// The frame ids of every source (`max_frames` at most per source), with the opened
/// datasets.
fn list_sources(
    sources: &[DataSource],
    max_frames: Option<usize>,
) -> Result<(Vec<Dataset>, Vec<Vec<FrameId>>)> {
    if sources.is_empty() {
        bail!("no training dataset given");
    }
    let mut datasets = Vec::new();
    let mut lists = Vec::new();
    for src in sources {
        let ds = src.open()?;
        let mut ids: Vec<FrameId> = ds
            .frame_ids()
            .with_context(|| format!("listing the frames of {}", src.describe()))?
            .into_iter()
            .filter(|f| src.split.as_ref().is_none_or(|s| &f.split == s))
            .collect();
        if let Some(m) = max_frames {
            ids.truncate(m);
        }
        if ids.is_empty() {
            bail!("{}: no frames listed", src.describe());
        }
        datasets.push(ds);
        lists.push(ids);
    }
    Ok((datasets, lists))
}

/// The sources' frames for a run: read into memory when their estimated size (RGB,
/// depth and masks of the first frame of each source, times its frame count) fits
/// `memory_gb` GiB, else streamed from disk. In memory, frames without an
/// instance of the set are skipped; streamed, they stay (background-only samples:
/// telling them apart would mean reading every frame first).
pub fn open_sources(
    sources: &[DataSource],
    objects: &ObjectSet,
    max_frames: Option<usize>,
    memory_gb: f64,
) -> Result<TrainFrames> {
    let memory_limit_bytes = (memory_gb.max(0.0) * (1u64 << 30) as f64) as u64;
    let (datasets, lists) = list_sources(sources, max_frames)?;
    let mut estimate = 0u64;
    for ((ds, ids), src) in datasets.iter().zip(&lists).zip(sources) {
        let f = ds
            .load_frame(&ids[0])
            .with_context(|| format!("loading the first frame of {}", src.describe()))?;
        let px = (f.rgb.width * f.rgb.height) as u64;
        estimate += ids.len() as u64 * px * (3 + 4 + f.gt.len() as u64);
    }
    if estimate <= memory_limit_bytes {
        return load_listed(sources, objects, datasets, lists);
    }
    let keep = objects.entries.iter().map(|e| e.obj_id).collect();
    let mut ids = Vec::new();
    let mut ranges = Vec::new();
    for (d, list) in lists.into_iter().enumerate() {
        let start = ids.len();
        ids.extend(list.into_iter().map(|id| (d, id)));
        ranges.push(start..ids.len());
    }
    Ok(TrainFrames {
        store: Store::Disk { datasets, ids, map: None },
        keep,
        ranges,
        dropped_instances: 0,
    })
}

/// Loads every frame of every source into memory (in parallel within a source), at
/// most `max_frames` per source. Instances of objects not in `objects` are dropped (a
/// model of a subset of a dataset's objects sees the others as background), and so
/// are instances without a visible mask; frames left without an instance are
/// skipped. Errors when a source has no usable frame.
pub fn load_sources(
    sources: &[DataSource],
    objects: &ObjectSet,
    max_frames: Option<usize>,
) -> Result<TrainFrames> {
    let (datasets, lists) = list_sources(sources, max_frames)?;
    load_listed(sources, objects, datasets, lists)
}

fn load_listed(
    sources: &[DataSource],
    objects: &ObjectSet,
    datasets: Vec<Dataset>,
    lists: Vec<Vec<FrameId>>,
) -> Result<TrainFrames> {
    let keep: Vec<u32> = objects.entries.iter().map(|e| e.obj_id).collect();
    let mut frames = Vec::new();
    let mut ranges = Vec::new();
    let mut dropped = 0usize;
    for ((ds, ids), src) in datasets.iter().zip(&lists).zip(sources) {
        let loaded: Vec<Frame> = ids
            .par_iter()
            .map(|id| ds.load_frame(id).map_err(anyhow::Error::from))
            .collect::<Result<Vec<_>>>()
            .with_context(|| format!("loading {}", src.describe()))?;
        let start = frames.len();
        for mut f in loaded {
            dropped += keep_known(&mut f, &keep);
            if !f.gt.is_empty() {
                frames.push(f);
            }
        }
        if frames.len() == start {
            bail!(
                "{}: no frame with an object of the set {} ({} frames listed)",
                src.describe(),
                objects.dir.display(),
                ids.len()
            );
        }
        ranges.push(start..frames.len());
    }
    Ok(TrainFrames { store: Store::Memory(frames), keep, ranges, dropped_instances: dropped })
}

/// SplitMix64 finaliser.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The order a run draws its frames in. Sample `k` picks a source with probability
/// proportional to its weight (a hash of seed and `k`; always source 0 when there is
/// one), then the next frame of that source's epoch-wise shuffle (epoch `e` of source
/// `s` is shuffled with seed `seed + e` for `s = 0`, a seed mixed with `s` otherwise).
/// Everything depends on the seed and `k` only: [`Sampler::skip`] to a resumed run's
/// sample gives the order an uninterrupted run has.
#[derive(Debug, Clone)]
pub struct Sampler {
    cumulative: Vec<f64>,
    sizes: Vec<usize>,
    seed: u64,
    k: u64,
    taken: Vec<u64>,
    perms: Vec<Option<(u64, Vec<usize>)>>,
}

impl Sampler {
    /// A sampler over sources of `sizes` frames with `weights` (same length, sizes
    /// > 0, weights > 0).
    pub fn new(sizes: &[usize], weights: &[f64], seed: u64) -> Result<Self> {
        if sizes.is_empty() || sizes.len() != weights.len() {
            bail!("sampler: {} sources but {} weights", sizes.len(), weights.len());
        }
        if sizes.contains(&0) || weights.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
            bail!("sampler: every source needs frames and a weight > 0");
        }
        let total: f64 = weights.iter().sum();
        let mut acc = 0.0;
        let cumulative = weights
            .iter()
            .map(|w| {
                acc += w / total;
                acc
            })
            .collect();
        Ok(Sampler {
            cumulative,
            sizes: sizes.to_vec(),
            seed,
            k: 0,
            taken: vec![0; sizes.len()],
            perms: vec![None; sizes.len()],
        })
    }

    fn source_of(&self, k: u64) -> usize {
        if self.sizes.len() == 1 {
            return 0;
        }
        let u = (mix64(mix64(self.seed ^ 0xDA7A_50CE) ^ k) >> 11) as f64 / (1u64 << 53) as f64;
        self.cumulative.iter().position(|&c| u < c).unwrap_or(self.sizes.len() - 1)
    }

    /// Skips `n` samples (replaying the source choices only).
    pub fn skip(&mut self, n: u64) {
        for _ in 0..n {
            let s = self.source_of(self.k);
            self.taken[s] += 1;
            self.k += 1;
        }
    }

    /// The next sample: `(source, frame index within the source)`.
    pub fn next_frame(&mut self) -> (usize, usize) {
        let s = self.source_of(self.k);
        self.k += 1;
        let c = self.taken[s];
        self.taken[s] += 1;
        let n = self.sizes[s];
        let epoch = c / n as u64;
        let seed = if s == 0 { self.seed } else { mix64(self.seed ^ mix64(s as u64)) };
        let perm = &mut self.perms[s];
        if perm.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut order: Vec<usize> = (0..n).collect();
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed.wrapping_add(epoch)));
            *perm = Some((epoch, order));
        }
        let i = perm.as_ref().map(|(_, o)| o[(c % n as u64) as usize]).unwrap_or(0);
        (s, i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_source_visits_every_frame_once_per_epoch() {
        let mut s = Sampler::new(&[7], &[1.0], 3).unwrap_or_else(|e| panic!("{e}"));
        for _ in 0..3 {
            let mut seen: Vec<usize> = (0..7).map(|_| s.next_frame().1).collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..7).collect::<Vec<_>>());
        }
        // The epoch shuffle is the one single-source runs always had: seed + epoch.
        let mut a = Sampler::new(&[5], &[1.0], 9).unwrap_or_else(|e| panic!("{e}"));
        let mut order: Vec<usize> = (0..5).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(9));
        assert_eq!((0..5).map(|_| a.next_frame().1).collect::<Vec<_>>(), order);
    }

    #[test]
    fn weights_set_the_mix_and_skipping_resumes_the_same_order() {
        let mut s = Sampler::new(&[10, 1000], &[3.0, 1.0], 1).unwrap_or_else(|e| panic!("{e}"));
        let all: Vec<(usize, usize)> = (0..8000).map(|_| s.next_frame()).collect();
        let share = all.iter().filter(|x| x.0 == 0).count() as f64 / all.len() as f64;
        assert!((share - 0.75).abs() < 0.02, "source 0 drew {share}");
        assert!(all.iter().all(|&(s, i)| i < [10, 1000][s]));
        for cut in [0, 1, 37, 4000] {
            let mut r = Sampler::new(&[10, 1000], &[3.0, 1.0], 1).unwrap_or_else(|e| panic!("{e}"));
            r.skip(cut as u64);
            let rest: Vec<(usize, usize)> = (cut..8000).map(|_| r.next_frame()).collect();
            assert_eq!(rest, all[cut..], "resumed at {cut}");
        }
        let mut other = Sampler::new(&[10, 1000], &[3.0, 1.0], 2).unwrap_or_else(|e| panic!("{e}"));
        let o: Vec<(usize, usize)> = (0..100).map(|_| other.next_frame()).collect();
        assert_ne!(o, all[..100], "another seed, another order");
        assert!(Sampler::new(&[3, 0], &[1.0, 1.0], 0).is_err());
        assert!(Sampler::new(&[3], &[0.0], 0).is_err());
        assert!(Sampler::new(&[3, 4], &[1.0], 0).is_err());
    }

    #[test]
    fn sources_parse_with_their_options() {
        let d = DataSource::parse("ycbv:list=image_sets/train.txt,weight=3")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.root, PathBuf::from("ycbv"));
        assert_eq!(
            (d.list.as_deref(), d.split.as_deref(), d.weight),
            (Some("image_sets/train.txt"), None, 3.0)
        );
        let d = DataSource::parse("runs/ds").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((d.root, d.split, d.weight), (PathBuf::from("runs/ds"), None, 1.0));
        let d = DataSource::parse("ds:split=train_pbr").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.split.as_deref(), Some("train_pbr"));
        let d = DataSource::parse("syn:synthetic=1,weight=4").unwrap_or_else(|e| panic!("{e}"));
        assert!(d.synthetic && d.weight == 4.0);
        for bad in
            ["ds:weight=0", "ds:weight=x", "ds:colour=red", "ds:split=a,oops", "ds:synthetic=maybe"]
        {
            assert!(DataSource::parse(bad).is_err(), "{bad}");
        }
    }
}
