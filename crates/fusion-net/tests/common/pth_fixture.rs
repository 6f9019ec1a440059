//! The micro FFB6D configuration of the `.pth` fixtures in `tests/data`, shared by
//! `examples/ffb6d_export_formula.rs` (which writes its weights) and
//! `tests/ffb6d_pth.rs` (which reads them back).

use fusion_net::ffb6d::Ffb6dConfig;

/// 17,447 parameters, 3 classes.
pub fn micro() -> Ffb6dConfig {
    Ffb6dConfig {
        k_n: 8,
        d_out: [2, 2, 4, 4],
        width_div: 32,
        resnet_blocks: [1, 1, 1, 1],
        ..Ffb6dConfig::tiny(3)
    }
}
