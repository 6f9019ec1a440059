//! PLY reader (ASCII and binary) in both units, plus the model extent check.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rgbd_io::LengthUnit;

fuzz_target!(|data: &[u8]| {
    let Some(p) = rgbd_io_fuzz::scratch("model.ply", data) else { return };
    let _ = rgbd_io::read_ply(&p, LengthUnit::Millimetre);
    let _ = rgbd_io::dataset::read_model_ply(&p, LengthUnit::Metre);
});
