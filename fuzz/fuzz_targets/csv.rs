//! BOP results CSV reader, and write → read of whatever it accepted.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let path = std::path::Path::new("results.csv");
    if let Ok(r) = rgbd_io::bop_csv::parse_results_csv(path, text) {
        // Anything accepted must format and parse back to the same count.
        if let Ok(s) = rgbd_io::bop_csv::format_results_csv(path, &r) {
            let back = rgbd_io::bop_csv::parse_results_csv(path, &s);
            assert_eq!(back.map(|b| b.len()).ok(), Some(r.len()));
        }
    }
});
