//! `cargo fuzz run pth_zip`: PyTorch's zip checkpoint format. An input that
//! starts with `PK` is a whole file; any other is a `data.pkl` pickle, put in
//! a well-formed archive (CRCs right) beside storages `0`..`15` of 256 bytes
//! each, so that mutations reach the pickle reader instead of stopping at a
//! CRC. Nothing may panic; what loads must read back, tensor by tensor.
#![no_main]

use std::io::Write;

use libfuzzer_sys::fuzz_target;

use dtp::models::weights::Weights;

fn archive(pickle: &[u8]) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opt = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", opt).unwrap();
    z.write_all(pickle).unwrap();
    for i in 0..16u8 {
        z.start_file(format!("archive/data/{i}"), opt).unwrap();
        z.write_all(&[i; 256]).unwrap();
    }
    z.finish().unwrap().into_inner()
}

fuzz_target!(|data: &[u8]| {
    let bytes = if data.starts_with(b"PK") {
        data.to_vec()
    } else {
        archive(data)
    };
    if let Ok(w) = Weights::from_bytes("fuzz.pth", bytes) {
        let names: Vec<String> = w.keys().map(String::from).collect();
        for n in names {
            let (dtype, shape, raw) = w.raw(&n).unwrap();
            assert_eq!(raw.len(), shape.iter().product::<usize>() * dtype.size());
            let _ = w.tensor_any(&n);
        }
    }
});
