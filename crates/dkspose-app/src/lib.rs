//! # dkspose-app
//!
//! The `dkspose` application on top of the [`dkspose`] facade: the training loops, the
//! evaluation reports, plots, overlays and depth statistics that the `dkspose` binary's
//! commands run. Errors are `anyhow` with context: this crate is the application edge;
//! the reusable pieces (object sets, preprocessing, the predictor) live in the facade.
//!
//! - [`train`]: the training loop of the compact network (DKS-weighted losses);
//! - [`train_ffb6d`]: the training driver of the full FFB6D network;
//! - [`eval`]: ADD-S / ADD(S) AUC and BOP evaluation over a dataset split, with a
//!   GT-sanity mode;
//! - [`overlay`], [`plot`]: pictures of estimated poses and curves;
//! - [`depth_stats`]: real or rendered depth against the GT models' rendered depth.

pub mod augment;
pub mod data;
pub mod depth_stats;
pub mod eval;
pub mod overlay;
pub mod plot;
pub mod train;
pub mod train_ffb6d;

/// An application error carrying a message that names the file or frame at fault.
pub(crate) fn data_err(msg: String) -> anyhow::Error {
    anyhow::Error::msg(msg)
}
