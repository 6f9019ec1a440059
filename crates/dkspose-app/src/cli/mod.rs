//! The `dkspose` commands, one module per group, and what they share.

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
