//! LineMOD YAML readers: gt.yml, info.yml, models_info.yml.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some(p) = rgbd_io_fuzz::scratch("gt.yml", data) else { return };
    let _ = rgbd_io::linemod::read_linemod_gt(&p);
    let _ = rgbd_io::linemod::read_linemod_info(&p);
    let _ = rgbd_io::linemod::read_linemod_models_info(&p);
});
