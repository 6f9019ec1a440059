//! Checkpoints: one `.safetensors` file holding every variable (f32, BatchNorm running
//! statistics included) and, in its metadata, the [`NetConfig`] as JSON.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::compact::layers::sorted_vars;
use crate::compact::{Model, NetConfig};
use crate::error::Ctx;
use crate::NetError;

/// The only metadata key: its value is the JSON of [`Header`]. (One key keeps the file
/// bytes deterministic; safetensors writes its metadata map in hash order.)
const KEY: &str = "fusion_net";
/// Format tag written by this version.
const FORMAT: &str = "dkspose-fusion-net/1";

/// Checkpoint metadata.
#[derive(Debug, Serialize, Deserialize)]
struct Header {
    /// Always [`FORMAT`].
    format: String,
    /// The network configuration.
    net_config: NetConfig,
}

fn ckpt_err(path: &Path, reason: impl Into<String>) -> NetError {
    NetError::Checkpoint { path: path.to_path_buf(), reason: reason.into() }
}

fn io_err(path: &Path, source: std::io::Error) -> NetError {
    NetError::Io { path: path.to_path_buf(), source }
}

impl Model {
    /// Writes weights and config to `path` (safetensors; the config sits in the metadata).
    ///
    /// Atomic: the data go to a temporary file in the same directory, which is flushed and
    /// renamed over `path`, so a crash never leaves a half-written checkpoint.
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        let vars = sorted_vars(&self.varmap).ctx("collecting variables")?;
        let header = Header { format: FORMAT.to_string(), net_config: self.cfg.clone() };
        let header = serde_json::to_string(&header)
            .map_err(|e| ckpt_err(path, format!("cannot encode config: {e}")))?;
        let tensors = vars.iter().map(|(n, v)| (n.clone(), v.as_tensor())).collect();
        write_f32_safetensors(path, tensors, (KEY, header), "reading weights")
    }

    /// Reads a checkpoint written by [`Model::save`].
    ///
    /// Errors name the file: missing or unreadable ([`NetError::Io`]); truncated/corrupt,
    /// without config, or whose tensors do not match the config (missing, extra, wrong
    /// shape or dtype) ([`NetError::Checkpoint`]).
    pub fn load(path: &Path) -> Result<Self, NetError> {
        let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| ckpt_err(path, format!("not a valid safetensors file ({e})")))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| ckpt_err(path, format!("not a valid safetensors file ({e})")))?;
        let meta = meta.metadata().as_ref().ok_or_else(|| ckpt_err(path, "no metadata"))?;
        let header = meta
            .get(KEY)
            .ok_or_else(|| ckpt_err(path, format!("no {KEY:?} entry in the metadata")))?;
        let header: Header = serde_json::from_str(header)
            .map_err(|e| ckpt_err(path, format!("bad {KEY:?} metadata: {e}")))?;
        if header.format != FORMAT {
            return Err(ckpt_err(path, format!("format {:?}, expected {FORMAT:?}", header.format)));
        }
        let cfg = header.net_config;
        let model = Model::new(cfg, 0).map_err(|e| ckpt_err(path, e.to_string()))?;
        let vars = sorted_vars(&model.varmap).ctx("collecting variables")?;
        let mut names: Vec<&str> = st.names();
        names.sort_unstable();
        if let Some(extra) =
            names.iter().find(|n| vars.binary_search_by(|(v, _)| v.as_str().cmp(*n)).is_err())
        {
            return Err(ckpt_err(path, format!("unexpected tensor {extra} (not in the network)")));
        }
        for (name, var) in &vars {
            let view =
                st.tensor(name).map_err(|_| ckpt_err(path, format!("missing tensor {name}")))?;
            if view.dtype() != Dtype::F32 {
                return Err(ckpt_err(
                    path,
                    format!("tensor {name} is {:?}, expected F32", view.dtype()),
                ));
            }
            if view.shape() != var.dims() {
                return Err(ckpt_err(
                    path,
                    format!(
                        "tensor {name} has shape {:?}, the config needs {:?}",
                        view.shape(),
                        var.dims()
                    ),
                ));
            }
            let t = Tensor::from_vec(view_f32(&view), view.shape(), &Device::Cpu)
                .ctx("loading a tensor")?;
            var.set(&t).map_err(|e| ckpt_err(path, format!("tensor {name}: {e}")))?;
        }
        Ok(model)
    }
}

/// Writes `data` to `<path>.tmp-<pid>` next to `path`, syncs it and renames it over `path`.
/// Writes `tensors` (f32, in the given order) and one metadata entry `(key, value)` as
/// a safetensors file, atomically; `what` names the tensors in a read error.
pub(crate) fn write_f32_safetensors(
    path: &Path,
    tensors: Vec<(String, &Tensor)>,
    (key, value): (&str, String),
    what: &'static str,
) -> Result<(), NetError> {
    let mut blobs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let vals = t.flatten_all().and_then(|t| t.to_vec1::<f32>()).ctx(what)?;
        let bytes = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        blobs.push((name, t.dims().to_vec(), bytes));
    }
    let views = blobs
        .iter()
        .map(|(n, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (n.as_str(), v))
                .map_err(|e| ckpt_err(path, format!("tensor {n}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta = HashMap::from([(key.to_string(), value)]);
    let data = safetensors::serialize(views, Some(meta))
        .map_err(|e| ckpt_err(path, format!("cannot serialise: {e}")))?;
    write_atomic(path, &data)
}

/// The values of an F32 safetensors view (little-endian).
pub(crate) fn view_f32(view: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

pub(crate) fn write_atomic(path: &Path, data: &[u8]) -> Result<(), NetError> {
    let file_name =
        path.file_name().ok_or_else(|| ckpt_err(path, "path has no file name"))?.to_os_string();
    let mut tmp_name = file_name;
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    let tmp: PathBuf = path.with_file_name(tmp_name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        // Best effort: do not leave the temporary file behind.
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err(path, e));
    }
    Ok(())
}
