//! MAT v5 parser and the YCB-Video meta interpretation on arbitrary bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("fuzz-meta.mat");
    if let Ok(m) = rgbd_io::mat::parse_mat(path, data) {
        for a in &m.arrays {
            let _ = a.at(&[0, 0, 0]);
        }
        let _ = rgbd_io::ycb::meta_from_mat(&m);
    }
});
